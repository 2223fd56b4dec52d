"""MPPI planner: toy optimum, proposals, warm start, batched == per-env; rerank's chunk ranking."""

import pytest
import torch

from lerobot_flowmpc.policies.flowmpc.planner import PlannerConfig, evaluate_trajectories, plan
from lerobot_flowmpc.policies.flowmpc.rerank import consensus_scores, rank_proposals
from lerobot_flowmpc.policies.flowmpc.world_model import StateWorldModel


def G() -> torch.Generator:
    """A seeded generator for calls whose random draws the test does not look at."""
    return torch.Generator().manual_seed(0)


class QuadraticToy:
    """z' = z + a, reward logit = -||z + a - goal||^2, Q = pi = 0: the best plan reaches goal, then stays."""

    def __init__(self, goal: torch.Tensor, num_q: int = 2):
        self.goal, self.num_q, self.action_dim = goal, num_q, goal.shape[-1]

    def encode(self, x):
        return x

    def next(self, z, a):
        return z + a

    def reward(self, z, a):
        return -(z + a - self.goal).pow(2).sum(-1)

    def q(self, z, a):
        return torch.zeros(self.num_q, *z.shape[:-1], dtype=z.dtype)

    def pi(self, z):
        return torch.zeros_like(z)


def test_evaluate_trajectories_exact():
    goal = torch.tensor([0.5, -0.25])
    wm = QuadraticToy(goal)
    x = torch.zeros(1, 1, 2)
    best = torch.stack([goal, torch.zeros(2)])[None, None]  # (1, 1, H=2, 2)
    # sum of sigmoid(0) twice: the known optimum J* = 1.
    assert evaluate_trajectories(wm, x, best).item() == pytest.approx(1.0, abs=1e-7)


@pytest.mark.parametrize("selection", ["mean", "sample_elite", "best"])
def test_mppi_converges_to_known_best_sequence(selection):
    goal = torch.tensor([[0.6, -0.3, 0.2], [-0.5, 0.4, 0.0]])
    x = torch.tensor([[0.1, 0.1, -0.1], [0.0, 0.0, 0.3]])
    wm = QuadraticToy(goal[:, None])  # goal broadcast over the K samples
    # Paper J with H=1: two actions planned.
    cfg = PlannerConfig(horizon=1, num_samples=512, iterations=8, num_elites=64, action_selection=selection)
    g = torch.Generator().manual_seed(0)
    action, mean = plan(wm, x, None, None, cfg, g)
    best = torch.stack([goal - x, torch.zeros_like(x)], 1)  # (B, H, A): reach the goal, then stay
    assert mean.shape == (2, 2, 3) and action.shape == (2, 3)
    torch.testing.assert_close(mean, best, atol=0.05, rtol=0)
    torch.testing.assert_close(action, best[:, 0], atol=0.08, rtol=0)


def test_all_proposals_result_is_one_of_them():
    torch.manual_seed(0)
    wm = StateWorldModel(5, 3, hidden_dim=16, num_layers=1, num_q=2, gamma=0.9, tau=0.01, rho=0.5)
    x = torch.randn(4, 5)
    proposals = torch.rand(4, 32, 6, 3) * 2 - 1  # (B, K_pi = K, H_fm, A)
    cfg = PlannerConfig(horizon=3, num_samples=32, num_elites=8)
    action, _ = plan(wm, x, proposals, None, cfg, torch.Generator().manual_seed(1))
    first = proposals[:, :, 0]  # (B, K, A)
    match = (first == action[:, None]).all(-1)  # exact equality with some proposal's first action
    assert match.any(1).all()


def test_warm_start_shifts_previous_mean():
    wm = QuadraticToy(torch.zeros(2))
    cfg = PlannerConfig(horizon=2, num_samples=16, iterations=0 + 1, num_elites=4, min_std=1e-6, max_std=1e-6)
    prev = torch.tensor([[[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]]])
    _, mean = plan(wm, torch.zeros(1, 2), None, prev, cfg, torch.Generator().manual_seed(0))
    # std ~ 0: every sample equals the shifted mean [prev_1, prev_2, 0].
    expected = torch.tensor([[[0.3, 0.4], [0.5, 0.6], [0.0, 0.0]]])
    torch.testing.assert_close(mean, expected, atol=1e-5, rtol=0)


def test_batched_equals_each_env_alone():
    torch.manual_seed(0)
    wm = StateWorldModel(6, 2, hidden_dim=32, num_layers=2, num_q=3, gamma=0.9, tau=0.01, rho=0.5).double()
    b = 3
    x = torch.randn(b, 6, dtype=torch.float64)
    proposals = torch.rand(b, 5, 4, 2, dtype=torch.float64) * 2 - 1
    prev = torch.rand(b, 4, 2, dtype=torch.float64) * 2 - 1  # (B, H+1, A)
    cfg = PlannerConfig(horizon=3, num_samples=64, num_elites=8, iterations=4)
    gens = [torch.Generator().manual_seed(10 + i) for i in range(b)]
    action, mean = plan(wm, x, proposals, prev, cfg, gens)
    for i in range(b):
        a_i, m_i = plan(
            wm,
            x[i : i + 1],
            proposals[i : i + 1],
            prev[i : i + 1],
            cfg,
            [torch.Generator().manual_seed(10 + i)],
        )
        torch.testing.assert_close(a_i[0], action[i], atol=1e-12, rtol=0)
        torch.testing.assert_close(m_i[0], mean[i], atol=1e-12, rtol=0)


def test_same_generator_seed_reproduces_and_actions_in_bounds():
    torch.manual_seed(0)
    wm = StateWorldModel(4, 2, hidden_dim=16, num_layers=1, num_q=2, gamma=0.9, tau=0.01, rho=0.5)
    x = torch.randn(2, 4)
    cfg = PlannerConfig(horizon=0, num_samples=64, num_elites=8)
    a1, m1 = plan(wm, x, None, None, cfg, torch.Generator().manual_seed(3), explore=True)
    a2, m2 = plan(wm, x, None, None, cfg, torch.Generator().manual_seed(3), explore=True)
    assert torch.equal(a1, a2) and torch.equal(m1, m2)
    assert a1.abs().max() <= 1.0


def test_bad_config_raises():
    wm = QuadraticToy(torch.zeros(2))
    with pytest.raises(ValueError, match="num_elites"):
        plan(wm, torch.zeros(1, 2), None, None, PlannerConfig(num_samples=8, num_elites=16), G())
    with pytest.raises(ValueError, match="plan draws its samples from the generator it is given, got None"):
        plan(wm, torch.zeros(1, 2), None, None, PlannerConfig(), None)  # no silent global random state
    with pytest.raises(ValueError, match="proposals exceed"):
        plan(wm, torch.zeros(1, 2), torch.zeros(1, 9, 3, 2), None, PlannerConfig(num_samples=8, num_elites=4),
             G())
    for bad, message in [
        ({"temperature": 0.0}, "temperature=0.0: must be > 0"),
        ({"min_std": 0.5, "max_std": 0.1}, "min_std=0.5, max_std=0.1: need 0 < min_std <= max_std"),
        ({"num_elites": 0}, "num_elites=0, num_samples=512: need 1 <= num_elites <= num_samples"),
        ({"iterations": 0}, "num_samples=512, iterations=0: must be >= 1"),
    ]:
        with pytest.raises(ValueError) as err:
            plan(wm, torch.zeros(1, 2), None, None, PlannerConfig(**bad), G())
        assert str(err.value) == f"PlannerConfig: {message}"


def test_proposal_init_refines_around_the_best_proposal():
    # Proposals: the goal offset by 0.3 (best) and far-off ones. With init from the proposals the Gaussian
    # samples start at the best proposal (temperature high: its weight ~1) and MPPI walks to the goal.
    goal = torch.tensor([[0.4, -0.2]])
    wm = QuadraticToy(goal[:, None])
    x = torch.zeros(1, 2)
    near = (goal + 0.3)[:, None, None]  # (1, 1, H=1, A)
    far = torch.full((1, 7, 1, 2), -1.0)
    proposals = torch.cat([near, far], 1)  # (1, K_pi=8, 1, A)
    cfg = PlannerConfig(
        horizon=0,
        num_samples=256,
        iterations=6,
        num_elites=32,
        temperature=50.0,
        max_std=0.5,
        action_selection="mean",
        sampling_init="proposals",
    )
    action, _ = plan(wm, x, proposals, None, cfg, torch.Generator().manual_seed(0))
    torch.testing.assert_close(action, goal, atol=0.03, rtol=0)


def test_proposal_init_with_zero_std_returns_the_best_proposal():
    goal = torch.tensor([[0.4, -0.2]])
    wm = QuadraticToy(goal[:, None])
    proposals = torch.tensor([[[[0.0, 0.0]], [[0.5, -0.1]], [[-0.9, 0.9]]]])  # (1, 3, 1, 2); best: index 1
    cfg = PlannerConfig(
        horizon=0,
        num_samples=16,
        iterations=2,
        num_elites=4,
        temperature=1e4,
        min_std=1e-7,
        max_std=1e-7,
        action_selection="mean",
        sampling_init="proposals",
    )
    action, _ = plan(wm, torch.zeros(1, 2), proposals, None, cfg, torch.Generator().manual_seed(0))
    # Every Gaussian sample sits on the best proposal, so the mean is that proposal (no warm start, no zero).
    torch.testing.assert_close(action, proposals[:, 1, 0], atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="sampling_init"):
        plan(
            wm,
            torch.zeros(1, 2),
            proposals,
            None,
            PlannerConfig(num_samples=8, num_elites=4, sampling_init="fm"),
            G(),
        )


def test_rank_proposals_picks_the_chunk_that_reaches_the_goal():
    goal = torch.tensor([[0.3, 0.1], [-0.2, 0.5]])
    wm = QuadraticToy(goal[:, None])
    x = torch.zeros(2, 2)
    g = torch.Generator().manual_seed(0)
    proposals = torch.rand(2, 6, 4, 2, generator=g) * 2 - 1  # (B, K_pi, Hf, A)
    proposals[0, 4, 0] = goal[0]  # exact hits at known indices
    proposals[1, 2, 0] = goal[1]
    chunk, value = rank_proposals(wm, x, proposals, PlannerConfig(horizon=0))
    assert value.shape == (2, 6) and value.argmax(1).tolist() == [4, 2]
    assert torch.equal(chunk[0], proposals[0, 4]) and torch.equal(chunk[1], proposals[1, 2])


class FirstActionQToy(QuadraticToy):
    """QuadraticToy with Q head i = -(i + 1) * ||a - goal||^2 at any state: Q_min is the last head's."""

    def q(self, z, a):
        scale = torch.arange(1, self.num_q + 1, dtype=a.dtype).view(-1, *[1] * (a.dim() - 1))  # (num_q, 1..)
        return -scale * (a - self.goal).pow(2).sum(-1)  # (num_q, ...)


def test_rank_proposals_by_q_scores_the_first_action_at_the_current_state():
    goal = torch.tensor([0.3, 0.1])
    wm = FirstActionQToy(goal, num_q=3)
    proposals = torch.zeros(2, 4, 3, 2)  # (B, K_pi, Hf, A)
    proposals[:, :, 0, 0] = torch.tensor([0.9, 0.3, -0.5, 0.6])  # chunk 1's first action is the goal
    proposals[:, 1, 0, 1] = 0.1
    cfg = PlannerConfig(horizon=2)  # J would roll out 3 actions; Q scores the first alone
    chunk, value = rank_proposals(wm, torch.zeros(2, 2), proposals, cfg, score="q")
    expected = -3 * (proposals[:, :, 0] - goal).pow(2).sum(-1)  # (B, K_pi): Q_min = the 3rd head
    torch.testing.assert_close(value, expected, atol=0, rtol=0)
    assert torch.equal(chunk, proposals[:, 1])
    later = proposals.clone()
    later[:, :, 1:] = torch.rand(2, 4, 2, 2, generator=torch.Generator().manual_seed(0)) * 2 - 1
    assert torch.equal(rank_proposals(wm, torch.zeros(2, 2), later, cfg, score="q")[1], value)  # a_1.. unused
    assert not torch.equal(rank_proposals(wm, torch.zeros(2, 2), later, cfg)[1],
                           rank_proposals(wm, torch.zeros(2, 2), proposals, cfg)[1])  # J uses them
    heads = torch.stack([-(i + 1) * (proposals[:, :, 0] - goal).pow(2).sum(-1) for i in range(3)])  # (3,B,K)
    cautious = PlannerConfig(horizon=0, uncertainty_coef=0.5)
    _, penalized = rank_proposals(wm, torch.zeros(2, 2), proposals, cautious, score="q")
    torch.testing.assert_close(penalized, expected - 0.5 * heads.std(0), atol=1e-6, rtol=0)  # - lambda * std
    _, mean = rank_proposals(wm, torch.zeros(2, 2), proposals, PlannerConfig(horizon=1, value_form="tdmpc2"),
                             score="q")  # TD-MPC2's form: the mean of the heads
    torch.testing.assert_close(mean, expected * 2 / 3, atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="score='v': must be one of"):
        rank_proposals(wm, torch.zeros(2, 2), proposals, PlannerConfig(horizon=0), score="v")


def test_rank_proposals_top_k_draws_uniformly_among_the_k_best():
    goal = torch.zeros(1, 1, 2)
    x = torch.zeros(4000, 2)  # one state, many draws
    dist = torch.tensor([0.5, 0.1, 0.9, 0.2, 0.7])  # chunk k's first action at distance dist[k] from the goal
    proposals = torch.zeros(4000, 5, 3, 2)  # (B, K_pi, Hf, A)
    proposals[:, :, :, 0] = dist[None, :, None]
    chunk, value = rank_proposals(QuadraticToy(goal), x, proposals, PlannerConfig(horizon=0), top_k=3,
                                  generator=torch.Generator().manual_seed(0))
    chosen = chunk[:, 0, 0]  # (B,): the distance identifies the chunk
    counts = [int((chosen == d).sum()) for d in dist]  # draws of each chunk
    assert counts[0] + counts[1] + counts[3] == 4000  # only the three best (closest) chunks
    assert all(1200 < counts[k] < 1467 for k in (0, 1, 3))  # each about a third (4000/3 = 1333)
    best, _ = rank_proposals(QuadraticToy(goal), x[:2], proposals[:2], PlannerConfig(horizon=0))
    assert best[:, 0, 0].tolist() == [dist[1].item()] * 2  # top_k = 1: the best, no generator needed
    with pytest.raises(ValueError, match="top_k=3 with 5 proposals"):
        rank_proposals(QuadraticToy(goal), x, proposals, PlannerConfig(horizon=0), top_k=3)
    with pytest.raises(ValueError, match="top_k=6 with 5 proposals"):
        rank_proposals(QuadraticToy(goal), x, proposals, PlannerConfig(horizon=0), top_k=6,
                       generator=torch.Generator())


class HeadsToy(QuadraticToy):
    """QuadraticToy whose Q heads are constants ``heads`` (so min, mean and std are known)."""

    def __init__(self, goal, heads):
        super().__init__(goal, num_q=len(heads))
        self.heads = torch.tensor(heads)

    def q(self, z, a):
        return self.heads.to(z.dtype).view(-1, *([1] * (z.dim() - 1))).expand(-1, *z.shape[:-1])


def test_paper_score_sums_h_plus_1_rewards_and_takes_the_min_head():
    goal = torch.tensor([0.5, -0.25])
    wm = HeadsToy(goal, [1.0, 3.0, 2.0])
    z = torch.zeros(1, 1, 2)
    # H=1: two actions; the first reaches the goal (logit 0), the second moves 1 away (logit -1).
    actions = torch.stack([goal, torch.tensor([1.0, 0.0])])[None, None]  # (1, 1, H+1=2, 2)
    r = torch.sigmoid(torch.tensor(0.0)) + torch.sigmoid(torch.tensor(-1.0))
    paper = evaluate_trajectories(wm, z, actions, PlannerConfig(horizon=1))
    assert paper.item() == pytest.approx((r + 1.0).item(), abs=1e-6)  # min over heads
    tdmpc2 = evaluate_trajectories(wm, z, actions, PlannerConfig(horizon=2, value_form="tdmpc2"))
    assert tdmpc2.item() == pytest.approx((r + 2.0).item(), abs=1e-6)  # mean over heads
    penalised = evaluate_trajectories(wm, z, actions, PlannerConfig(horizon=1, uncertainty_coef=0.5))
    assert penalised.item() == pytest.approx((r + 1.0 - 0.5 * 1.0).item(), abs=1e-6)  # std of {1,2,3} = 1
    discounted = evaluate_trajectories(wm, z, actions, PlannerConfig(horizon=1, planning_discount=0.5))
    expected = torch.sigmoid(torch.tensor(0.0)) + 0.5 * torch.sigmoid(torch.tensor(-1.0)) + 0.25 * 1.0
    assert discounted.item() == pytest.approx(expected.item(), abs=1e-6)


def test_plan_length_follows_the_score_form():
    wm = QuadraticToy(torch.zeros(2))
    short = PlannerConfig(horizon=1, num_samples=8, num_elites=2)
    _, mean = plan(wm, torch.zeros(3, 2), None, None, short, G())
    assert mean.shape == (3, 2, 2)  # (B, H+1, A)
    cfg = PlannerConfig(horizon=1, num_samples=8, num_elites=2, value_form="tdmpc2")
    assert plan(wm, torch.zeros(3, 2), None, None, cfg, G())[1].shape == (3, 1, 2)
    with pytest.raises(ValueError, match="shorter than the 2 planned"):
        plan(wm, torch.zeros(1, 2), torch.zeros(1, 2, 1, 2), None, PlannerConfig(horizon=1, num_samples=8,
                                                                                  num_elites=2), G())
    with pytest.raises(ValueError, match="value_form"):
        plan(wm, torch.zeros(1, 2), None, None, PlannerConfig(num_samples=8, num_elites=2, value_form="x"),
             G())


class FarToy(QuadraticToy):
    """Dynamics that throw the state to 100; the reward reads the state, so clipping changes J exactly."""

    def next(self, z, a):
        return z + 100.0

    def reward(self, z, a):
        return z.sum(-1)


def test_state_clip_bounds_predicted_states():
    wm = FarToy(torch.zeros(2))
    z = torch.zeros(1, 1, 2)
    actions = torch.zeros(1, 1, 2, 2)  # two steps: the second reward reads the predicted state
    clipped = evaluate_trajectories(wm, z, actions, PlannerConfig(horizon=1, state_clip=5.0))
    expected = torch.sigmoid(torch.tensor(0.0)) + torch.sigmoid(torch.tensor(10.0))  # state 5 + 5
    assert clipped.item() == pytest.approx(expected.item(), abs=1e-6)


def test_residual_samples_stay_next_to_the_proposals():
    # Reward prefers +1 on every coordinate, so unconstrained MPPI would run to the bound; residual
    # sampling with std 0.01 and 3 iterations can move at most a few std from an FM chunk.
    wm = QuadraticToy(torch.ones(1, 1, 2))
    proposals = torch.tensor([[[[-0.5, -0.5]], [[0.0, 0.0]]]])  # (1, K_pi=2, 1, 2)
    cfg = PlannerConfig(horizon=0, num_samples=64, num_elites=8, iterations=3, sampling_init="residual",
                        residual_std=0.01, action_selection="best")
    action, _ = plan(wm, torch.zeros(1, 2), proposals, None, cfg, torch.Generator().manual_seed(0))
    assert (action - proposals[0, 1, 0]).abs().max() < 0.2  # near the better proposal, not at +1
    assert (action > 0).all()  # and refined towards the optimum
    exact = PlannerConfig(horizon=0, num_samples=16, num_elites=4, sampling_init="residual", residual_std=0.0,
                          action_selection="best")
    a0, _ = plan(wm, torch.zeros(1, 2), proposals, None, exact, torch.Generator().manual_seed(0))
    assert torch.equal(a0, proposals[:, 1, 0])  # zero residual: exactly the best proposal


def test_residual_mppi_finds_the_optimum_near_a_proposal():
    goal = torch.tensor([[0.4, -0.2]])
    wm = QuadraticToy(goal[:, None])
    proposals = torch.cat([(goal + 0.15)[:, None, None], torch.full((1, 5, 1, 2), -1.0)], 1)  # (1, 6, 1, 2)
    cfg = PlannerConfig(horizon=0, num_samples=256, iterations=6, num_elites=16, temperature=50.0,
                        sampling_init="residual", residual_std=0.05, action_selection="best")
    action, _ = plan(wm, torch.zeros(1, 2), proposals, None, cfg, torch.Generator().manual_seed(0))
    torch.testing.assert_close(action, goal, atol=0.03, rtol=0)


def test_trust_region_keeps_every_candidate_next_to_the_anchor():
    # The optimum (+1, +1) lies outside the region around the anchor (0, 0): MPPI ends on the region's edge.
    wm = QuadraticToy(torch.ones(1, 1, 2))
    anchor = torch.zeros(1, 1, 1, 2)
    far = torch.ones(1, 3, 1, 2)  # proposals at the optimum, clamped into the region too
    cfg = PlannerConfig(horizon=0, num_samples=64, num_elites=8, iterations=3, trust_radius=0.25,
                        action_selection="best")
    action, mean = plan(wm, torch.zeros(1, 2), torch.cat([anchor, far], 1), None, cfg,
                        torch.Generator().manual_seed(0))
    torch.testing.assert_close(action, torch.full((1, 2), 0.25), atol=1e-6, rtol=0)
    assert mean.abs().max() <= 0.25 + 1e-6
    explored, _ = plan(wm, torch.zeros(1, 2), torch.cat([anchor, far], 1), None, cfg,
                       torch.Generator().manual_seed(0), explore=True)
    assert explored.abs().max() <= 0.25 + 1e-6  # exploration noise stays inside the region as well
    zero = PlannerConfig(horizon=0, num_samples=16, num_elites=4, trust_radius=0.0)
    a0, _ = plan(wm, torch.zeros(1, 2), torch.cat([anchor + 0.3, far], 1), None, zero,
                 torch.Generator().manual_seed(0))
    assert torch.equal(a0, torch.full((1, 2), 0.3))  # radius 0: the anchor's action exactly


def test_anchor_margin_deviates_only_for_a_clear_gain():
    goal = torch.tensor([[0.4, -0.2]])
    wm = QuadraticToy(goal[:, None])
    anchor = torch.zeros(1, 1, 1, 2)  # logit -0.2 -> J = sigmoid(-0.2)
    best = goal[:, None, None]  # logit 0 -> J = 0.5, a gain of 0.5 - sigmoid(-0.2) = 0.0498
    proposals = torch.cat([anchor, best], 1)  # (1, 2, 1, 2)
    gain = 0.5 - torch.sigmoid(torch.tensor(-0.2)).item()
    for margin, expected in ((gain - 1e-3, goal), (gain + 1e-3, torch.zeros(1, 2))):
        cfg = PlannerConfig(horizon=0, num_samples=2, num_elites=2, iterations=1, anchor_margin=margin,
                            action_selection="best")
        action, _ = plan(wm, torch.zeros(1, 2), proposals, None, cfg, torch.Generator().manual_seed(0))
        torch.testing.assert_close(action, expected, atol=1e-7, rtol=0)


def test_trust_scale_follows_the_fm_where_its_proposals_agree():
    # Coordinate 0: proposals agree (std 0) -> the anchor's value exactly; coordinate 1: they disagree
    # (values 0 and 0.5, std 0.25 * sqrt(4/3)) -> MPPI may move within k * std towards the optimum +1.
    wm = QuadraticToy(torch.ones(1, 1, 2))
    proposals = torch.tensor([[[[0.2, 0.0]], [[0.2, 0.5]], [[0.2, 0.0]], [[0.2, 0.5]]]])  # (1, 4, 1, 2)
    spread = proposals[0, :, 0, 1].std().item()
    cfg = PlannerConfig(horizon=0, num_samples=64, num_elites=8, iterations=3, trust_scale=1.0,
                        action_selection="best")
    action, _ = plan(wm, torch.zeros(1, 2), proposals, None, cfg, torch.Generator().manual_seed(0))
    assert action[0, 0].item() == pytest.approx(0.2, abs=1e-7)
    assert action[0, 1].item() == pytest.approx(spread, abs=1e-6)  # the region's edge nearest +1
    capped = PlannerConfig(horizon=0, num_samples=64, num_elites=8, iterations=3, trust_scale=1.0,
                           trust_radius=0.1, action_selection="best")
    action, _ = plan(wm, torch.zeros(1, 2), proposals, None, capped, torch.Generator().manual_seed(0))
    assert action[0, 1].item() == pytest.approx(0.1, abs=1e-6)  # trust_radius caps the scaled radius


@pytest.mark.parametrize("selection", ["sample_elite", "mean"])
def test_anchor_margin_judges_the_executed_sequence(selection):
    # Two candidates only: the anchor and a better one 0.0498 above it. Every selection executes one of
    # them (mean: temperature so high that the mean is the better one), so the gate decides exactly.
    goal = torch.tensor([[0.4, -0.2]])
    wm = QuadraticToy(goal[:, None])
    proposals = torch.cat([torch.zeros(1, 1, 1, 2), goal[:, None, None]], 1)  # (1, 2, 1, 2)
    gain = 0.5 - torch.sigmoid(torch.tensor(-0.2)).item()
    for margin, expected in ((gain - 1e-3, goal), (gain + 1e-3, torch.zeros(1, 2))):
        cfg = PlannerConfig(horizon=0, num_samples=2, num_elites=2, iterations=1, anchor_margin=margin,
                            temperature=1e6, action_selection=selection)
        action, _ = plan(wm, torch.zeros(1, 2), proposals, None, cfg, torch.Generator().manual_seed(0))
        torch.testing.assert_close(action, expected, atol=1e-6, rtol=0)


class NaNToy(QuadraticToy):
    def reward(self, z, a):
        return torch.full(z.shape[:-1], float("nan"))


def test_anchor_margin_keeps_the_fm_action_when_scores_are_nan():
    wm = NaNToy(torch.zeros(2))
    proposals = torch.tensor([[[[0.3, 0.1]], [[0.9, 0.9]]]])  # (1, 2, 1, 2); anchor first
    cfg = PlannerConfig(horizon=0, num_samples=8, num_elites=2, anchor_margin=0.0, action_selection="best")
    action, _ = plan(wm, torch.zeros(1, 2), proposals, None, cfg, torch.Generator().manual_seed(0))
    assert torch.equal(action, proposals[:, 0, 0])


def test_hold_reward_keeps_the_fm_action_where_it_already_earns_reward():
    # Env 0's anchor [0.2, 0] earns logit -0.08, r = sigmoid(-0.08) = 0.4800; env 1's anchor [-0.4, 0.4] earns
    # logit -0.72. Without the hold, "best" executes the optimum (the goal, r = 0.5) in both envs.
    goal = torch.tensor([[0.4, -0.2], [0.4, -0.2]])
    wm = QuadraticToy(goal[:, None])
    anchors = torch.tensor([[0.2, 0.0], [-0.4, 0.4]])[:, None, None]  # (2, 1, 1, 2)
    proposals = torch.cat([anchors, goal[:, None, None]], 1)  # (2, 2, 1, 2)
    r0 = torch.sigmoid(torch.tensor(-0.08)).item()
    for hold, expected in ((None, goal), (r0 + 1e-4, goal),
                           (r0 - 1e-4, torch.stack([anchors[0, 0, 0], goal[1]]))):
        cfg = PlannerConfig(horizon=0, num_samples=2, num_elites=2, iterations=1, hold_reward=hold,
                            action_selection="best")
        action, _ = plan(wm, torch.zeros(2, 2), proposals, None, cfg, torch.Generator().manual_seed(0))
        torch.testing.assert_close(action, expected, atol=1e-7, rtol=0)
    with pytest.raises(ValueError) as err:
        plan(wm, torch.zeros(2, 2), proposals, None, PlannerConfig(hold_reward=1.5), G())
    assert str(err.value) == "PlannerConfig: hold_reward=1.5: must be in [0, 1] or null (off)"


def test_consensus_ranks_the_medoid_first_not_the_chunk_nearest_the_mean():
    """Four chunks at -1.0, -0.8, -0.6, -0.4 and one at 3.0 (an outlier, clamped to 1.0 as every ranked chunk
    is): the mean (-0.36) is nearest the -0.4 chunk, the medoid (least summed distance: 0.4 + 0.2 + 0.2 + 1.6
    = 2.4, against 2.6 for -0.4) is -0.6."""
    levels = torch.tensor([3.0, -1.0, -0.6, -0.4, -0.8])
    chunks = levels.view(1, 5, 1, 1).expand(2, 5, 3, 2).clone()  # (B, K_pi, Hf, A)
    chunks[1] = chunks[1, [2, 3, 4, 0, 1]]  # env 1: the same chunks in another order, medoid at index 0
    cfg = PlannerConfig(horizon=0)  # plan_length 1: the first action only
    chosen, value = rank_proposals(None, torch.zeros(2, 3), chunks, cfg, score="consensus")  # no world model
    assert value.argmax(1).tolist() == [2, 0] and torch.equal(chosen, chunks[[0, 1], [2, 0]])
    clamped = chunks[:, :, 0].clamp(-1.0, 1.0)  # (B, K_pi, A)
    mean_nearest = (clamped - clamped.mean(1, keepdim=True)).norm(dim=-1).argmin(1)  # (B,)
    assert mean_nearest.tolist() == [3, 1]  # the chunk nearest the mean is another one
    step = 2 ** 0.5  # one step of the first action: L2 over A = 2 coordinates at equal offsets
    torch.testing.assert_close(value[0], -step * torch.tensor([6.8, 3.2, 2.4, 2.6, 2.6]), atol=1e-6, rtol=0)
    later = chunks.clone()
    later[:, :, 1:] = torch.rand(2, 5, 2, 2, generator=G()) * 2 - 1
    loop = torch.stack([torch.stack([-sum((c_i - c_j).norm() for c_j in env) for c_i in env])
                        for env in later[:, :, :2].flatten(2)])  # (B, K_pi) by hand, over 2 actions
    torch.testing.assert_close(consensus_scores(later[:, :, :2]), loop, atol=1e-6, rtol=0)
    assert torch.equal(rank_proposals(None, torch.zeros(2, 3), later, cfg, score="consensus")[1], value)
    assert not torch.equal(rank_proposals(None, torch.zeros(2, 3), later, PlannerConfig(horizon=1),
                                          score="consensus")[1], value)  # plan_length 2: a_1 counts
    broken = chunks.clone()
    broken[0, 2, 0, 1] = float("nan")  # env 0's medoid: NaN; the others rank as without it
    chosen, value = rank_proposals(None, torch.zeros(2, 3), broken, cfg, score="consensus")
    without = consensus_scores(chunks[:1, [0, 1, 3, 4], :1].clamp(-1.0, 1.0))  # (1, 4)
    assert value[0, 2].isnan() and torch.equal(value[0, [0, 1, 3, 4]], without[0])
    assert torch.equal(chosen[0], chunks[0, 3])  # -0.4 and -0.8 tie as medoid of the rest: the first wins
    assert torch.equal(value[1], consensus_scores(chunks[1:, :, :1].clamp(-1.0, 1.0))[0])  # env 1 untouched


def test_rerank_pool_chooses_by_the_score_among_the_most_typical_chunks():
    """Q prefers the first action nearest the goal 0.9: chunk 0 (an outlier at 0.9) wins over all, chunk 3
    (0.2) wins among the 2 most typical ones (0.2 and 0.1; summed distances 1.2 and 1.3, against 1.4 for 0.4,
    1.6 for 0.0 and 2.9 for 0.9, times sqrt(2))."""
    goal = torch.tensor([0.9, 0.9])
    wm = FirstActionQToy(goal, num_q=2)
    levels = torch.tensor([0.9, 0.0, 0.1, 0.2, 0.4])
    proposals = levels.view(1, 5, 1, 1).expand(2, 5, 3, 2).clone()  # (B, K_pi, Hf, A)
    cfg = PlannerConfig(horizon=0)
    chosen, value = rank_proposals(wm, torch.zeros(2, 2), proposals, cfg, score="q")
    assert torch.equal(chosen, proposals[:, 0])
    pooled, pooled_value = rank_proposals(wm, torch.zeros(2, 2), proposals, cfg, score="q", pool=2)
    assert torch.equal(pooled, proposals[:, 3]) and torch.equal(pooled_value, value)  # the scores: unmasked
    torch.testing.assert_close(consensus_scores(proposals[:1, :, :1])[0],
                               -(2 ** 0.5) * torch.tensor([2.9, 1.6, 1.3, 1.2, 1.4]), atol=1e-6, rtol=0)
    assert torch.equal(rank_proposals(wm, torch.zeros(2, 2), proposals, cfg, score="q", pool=5)[0], chosen)
    drawn = {int(rank_proposals(wm, torch.zeros(2, 2), proposals, cfg, top_k=2, generator=torch.Generator(
        ).manual_seed(s), score="q", pool=2)[0][0, 0, 0].mul(10).round()) for s in range(20)}
    assert drawn == {1, 2}  # top_k = 2 within a pool of 2: both pool chunks drawn, nothing else
    nan_q = FirstActionQToy(goal, num_q=2)
    nan_q.q = lambda z, a: torch.full((2, *a.shape[:-1]), float("nan"))  # every score NaN
    assert torch.equal(rank_proposals(nan_q, torch.zeros(2, 2), proposals, cfg, score="q", pool=2)[0],
                       proposals[:, 2])  # still a pool chunk: the first of the pool's
    broken = proposals.clone()
    broken[:, 2, 0, 0] = float("nan")  # 0.1 has a NaN: out of the pool, which is then 0.2, 0.4 and 0.0
    low = FirstActionQToy(-goal, num_q=2)  # Q prefers the lowest first action: 0.0, the pool's third
    chosen = rank_proposals(low, torch.zeros(2, 2), broken, cfg, score="q", pool=3)[0]
    assert torch.equal(chosen, proposals[:, 1])
    time_varying = proposals.clone()
    time_varying[:, 3, 1] = 5.0  # chunk 3's 2nd action (clamped to 1.0) is far off: out of a 2-action pool
    two = PlannerConfig(horizon=1)  # plan_length 2
    chosen = rank_proposals(wm, torch.zeros(2, 2), time_varying, two, score="q", pool=2)[0]
    assert torch.equal(chosen, time_varying[:, 4].clamp(-1.0, 1.0))
    for bad in (6, 1):
        with pytest.raises(ValueError, match=f"pool={bad}, top_k=2, 5 proposals: need top_k <= pool <= 5"):
            rank_proposals(wm, torch.zeros(2, 2), proposals, cfg, top_k=2, generator=G(), score="q", pool=bad)
