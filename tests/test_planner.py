"""MPPI planner: toy optimum, proposals, warm start, batched == per-env."""

import pytest
import torch

from lerobot_flowmpc.policies.flowmpc.planner import (
    PlannerConfig,
    evaluate_trajectories,
    plan,
    rank_proposals,
)
from lerobot_flowmpc.policies.flowmpc.world_model import StateWorldModel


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


@pytest.mark.parametrize("selection", ["mean", "sample_elite"])
def test_mppi_converges_to_known_best_sequence(selection):
    goal = torch.tensor([[0.6, -0.3, 0.2], [-0.5, 0.4, 0.0]])
    x = torch.tensor([[0.1, 0.1, -0.1], [0.0, 0.0, 0.3]])
    wm = QuadraticToy(goal[:, None])  # goal broadcast over the K samples
    cfg = PlannerConfig(horizon=2, num_samples=512, iterations=8, num_elites=64, action_selection=selection)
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
    cfg = PlannerConfig(horizon=3, num_samples=16, iterations=0 + 1, num_elites=4, min_std=1e-6, max_std=1e-6)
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
    prev = torch.rand(b, 3, 2, dtype=torch.float64) * 2 - 1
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
    cfg = PlannerConfig(horizon=1, num_samples=64, num_elites=8)
    a1, m1 = plan(wm, x, None, None, cfg, torch.Generator().manual_seed(3), explore=True)
    a2, m2 = plan(wm, x, None, None, cfg, torch.Generator().manual_seed(3), explore=True)
    assert torch.equal(a1, a2) and torch.equal(m1, m2)
    assert a1.abs().max() <= 1.0


def test_bad_config_raises():
    wm = QuadraticToy(torch.zeros(2))
    with pytest.raises(ValueError, match="num_elites"):
        plan(wm, torch.zeros(1, 2), None, None, PlannerConfig(num_samples=8, num_elites=16))
    with pytest.raises(ValueError, match="proposals exceed"):
        plan(wm, torch.zeros(1, 2), torch.zeros(1, 9, 3, 2), None, PlannerConfig(num_samples=8, num_elites=4))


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
        horizon=1,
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
        horizon=1,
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
        )


def test_rank_proposals_picks_the_chunk_that_reaches_the_goal():
    goal = torch.tensor([[0.3, 0.1], [-0.2, 0.5]])
    wm = QuadraticToy(goal[:, None])
    x = torch.zeros(2, 2)
    g = torch.Generator().manual_seed(0)
    proposals = torch.rand(2, 6, 4, 2, generator=g) * 2 - 1  # (B, K_pi, Hf, A)
    proposals[0, 4, 0] = goal[0]  # exact hits at known indices
    proposals[1, 2, 0] = goal[1]
    chunk, value = rank_proposals(wm, x, proposals, PlannerConfig(horizon=1))
    assert value.shape == (2, 6) and value.argmax(1).tolist() == [4, 2]
    assert torch.equal(chunk[0], proposals[0, 4]) and torch.equal(chunk[1], proposals[1, 2])
