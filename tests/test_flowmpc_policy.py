"""FlowMPC policy: losses via forward, frozen FM, planner modes, self-contained checkpoints, processors."""

import json
import shutil

import pytest
import torch

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from lerobot_flowmpc.policies.flowmpc.configuration_flowmpc import FlowMPCConfig
from lerobot_flowmpc.policies.flowmpc.modeling_flowmpc import FlowMPCPolicy, check_dataset_features
from lerobot_flowmpc.policies.flowmpc.processor_flowmpc import make_flowmpc_pre_post_processors

STATE, ACT, CAM = OBS_STATE, ACTION, f"{OBS_IMAGES}.base_camera"
D_S, B = 7, 4
ACTION_DIM, IMG = 4, 32  # of the tiny FM checkpoints (tests/conftest.py), checked in fm_dirs


@pytest.fixture(scope="module")
def fm_dirs(fm_checkpoint):
    dirs = {cam: fm_checkpoint(state_dim=D_S, with_camera=cam) for cam in (True, False)}
    cfg = json.loads((dirs[True] / "config.json").read_text())
    assert cfg["output_features"][ACT]["shape"] == [ACTION_DIM]
    assert cfg["input_features"][CAM]["shape"] == [3, IMG, IMG]
    return dirs


def small_cfg(fm_dir, **kw) -> FlowMPCConfig:
    args = dict(
        fm_policy_path=str(fm_dir),
        device="cpu",
        hidden_dim=32,
        num_layers=1,
        num_q=2,
        latent_dim=16,
        num_samples=32,
        num_fm_samples=8,
        num_elites=8,
        iterations=2,
        push_to_hub=False,
    )
    args.update(kw)
    return FlowMPCConfig(**args)


def make_batch(steps: int, with_camera: bool, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    batch = {
        STATE: torch.rand(B, steps + 1, D_S, generator=g) * 2 - 1,
        ACT: torch.rand(B, steps, ACTION_DIM, generator=g) * 2 - 1,
        "next.reward": (torch.rand(B, steps, 1, generator=g) > 0.5).float(),
        "next.done": torch.tensor([[False], [True], [False], [False]]),
        "observation.state_is_pad": torch.zeros(B, steps + 1, dtype=torch.bool),
        "action_is_pad": torch.zeros(B, steps, dtype=torch.bool),
    }
    if with_camera:
        batch[CAM] = torch.randn(B, steps + 1, 3, IMG, IMG, generator=g)
    return batch


def obs(with_camera: bool, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    o = {STATE: torch.rand(2, D_S, generator=g) * 2 - 1}
    if with_camera:
        o[CAM] = torch.randn(2, 3, IMG, IMG, generator=g)
    return o


@pytest.mark.parametrize("variant,horizon", [("state", 1), ("latent", 3)])
def test_forward_trains_world_model_and_fm_stays_frozen(fm_dirs, variant, horizon):
    torch.manual_seed(0)
    policy = FlowMPCPolicy(small_cfg(fm_dirs[True], world_model=variant, horizon=horizon))
    assert policy.x_dim == D_S + policy.fm.viz_dim and policy.fm.viz_dim > 0
    fm_before = {k: v.clone() for k, v in policy.fm.state_dict().items()}
    batch = make_batch(policy.config.train_horizon, with_camera=True)
    snapshot = {k: v.clone() for k, v in batch.items()}
    policy.train()
    assert not policy.fm.training
    opt = torch.optim.Adam(policy.get_optim_params(), lr=3e-3)
    losses = []
    for _ in range(25):
        loss, info = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        policy.update()
        losses.append(loss.item())
        assert all(torch.isfinite(torch.tensor(v)) for v in info.values())
    assert losses[-1] < losses[0]
    assert all(p.grad is None for p in policy.fm.parameters())
    for k, v in policy.fm.state_dict().items():
        assert torch.equal(v, fm_before[k]), k
    assert batch.keys() == snapshot.keys() and all(torch.equal(batch[k], snapshot[k]) for k in batch)


def test_wrong_slice_length_and_missing_reward_are_clear_errors(fm_dirs):
    policy = FlowMPCPolicy(small_cfg(fm_dirs[False], world_model="latent", horizon=2))
    with pytest.raises(ValueError, match="3 frames"):
        policy.forward(make_batch(1, with_camera=False))
    batch = make_batch(2, with_camera=False)
    del batch["next.reward"]
    with pytest.raises(ValueError, match="flowmpc-collect"):
        policy.forward(batch)
    with pytest.raises(ValueError, match="flowmpc-collect"):
        check_dataset_features({STATE: {}, ACT: {}})


@pytest.mark.parametrize("with_camera", [True, False])
def test_modes_fm_calls_and_warm_start(fm_dirs, with_camera):
    policy = FlowMPCPolicy(small_cfg(fm_dirs[with_camera], horizon=2)).eval()
    calls = []
    orig = policy.fm.sample_action_chunks

    def counting(batch, num_samples, generator=None, z_viz=None):
        calls.append(num_samples)
        assert batch[STATE].shape[1] == policy.fm_config.n_obs_steps
        return orig(batch, num_samples, generator=generator, z_viz=z_viz)

    policy.fm.sample_action_chunks = counting
    a = policy.select_action(obs(with_camera))
    policy.select_action(obs(with_camera, seed=1))
    assert a.shape == (2, ACTION_DIM) and a.abs().max() <= 1
    assert calls == [8, 8] and policy._prev_mean.shape == (2, 3, ACTION_DIM)  # (B, H+1, A): paper J
    policy.reset()
    assert policy._prev_mean is None and len(policy._history) == 0

    def no_fm(*args, **kwargs):
        raise AssertionError("the FM policy must not be sampled with num_fm_samples=0")

    for cfg_kw in ({"mode": "mppi"}, {"num_fm_samples": 0}):
        p = FlowMPCPolicy(small_cfg(fm_dirs[with_camera], horizon=2, **cfg_kw)).eval()
        p.fm.sample_action_chunks = no_fm
        assert p.select_action(obs(with_camera)).shape == (2, ACTION_DIM)


def test_fm_only_mode_is_the_fm_policy(fm_dirs):
    policy = FlowMPCPolicy(small_cfg(fm_dirs[True], mode="fm_only")).eval()
    o = obs(True)
    torch.manual_seed(5)
    a = policy.select_action(o)
    policy.reset()
    torch.manual_seed(5)
    assert torch.equal(a, policy.fm.select_action(o))


@pytest.mark.parametrize("variant", ["state", "latent"])
def test_self_contained_checkpoint_round_trip(fm_dirs, tmp_path, variant):
    fm_copy = tmp_path / "fm_copy"
    shutil.copytree(fm_dirs[True], fm_copy)
    torch.manual_seed(0)
    policy = FlowMPCPolicy(small_cfg(fm_copy, world_model=variant, horizon=2))
    opt = torch.optim.Adam(policy.get_optim_params(), lr=1e-3)
    for _ in range(3):
        loss, _ = policy.forward(make_batch(policy.config.train_horizon, with_camera=True))
        opt.zero_grad()
        loss.backward()
        opt.step()
        policy.update()
    ckpt = tmp_path / "ckpt"
    policy.save_pretrained(ckpt)
    pre, post = make_flowmpc_pre_post_processors(policy.config)
    pre.save_pretrained(ckpt)
    post.save_pretrained(ckpt)
    shutil.rmtree(fm_copy)  # the FM checkpoint is gone: loading must not need it

    loaded = FlowMPCPolicy.from_pretrained(ckpt)
    policy.eval().reset()
    policy.seed(0)
    loaded.seed(0)
    for step in range(3):
        o = obs(True, seed=step)
        assert torch.equal(policy.select_action(o), loaded.select_action(o))
    sd, sd2 = policy.state_dict(), loaded.state_dict()
    assert sd.keys() == sd2.keys() and all(torch.equal(sd[k], sd2[k]) for k in sd)

    from lerobot.processor import PolicyProcessorPipeline

    pre2 = PolicyProcessorPipeline.from_pretrained(ckpt, config_filename="policy_preprocessor.json")
    norm = next(s for s in pre2.steps if type(s).__name__ == "NormalizerProcessorStep")
    torch.testing.assert_close(torch.as_tensor(norm.stats[STATE]["max"]), torch.ones(D_S))  # FM stats: max 1


def test_processor_uses_fm_stats_not_dataset_stats(fm_dirs, fake_stats):
    cfg = small_cfg(fm_dirs[True])
    pre, post = make_flowmpc_pre_post_processors(cfg, dataset_stats=fake_stats(D_S, True, offset=3.0))
    names = [s.__class__.__name__ for s in pre.steps]
    assert names == [
        "RenameObservationsProcessorStep",
        "AddBatchDimensionProcessorStep",
        "DeviceProcessorStep",
        "NormalizerProcessorStep",
    ]
    fm = fake_stats(D_S, True)
    out = pre(
        {
            STATE: torch.full((D_S,), 1.0),
            CAM: torch.full((3, IMG, IMG), 0.75),
            ACT: torch.full((ACTION_DIM,), 2.0),
        }
    )
    torch.testing.assert_close(out[STATE], torch.ones(1, D_S))  # max of the FM stats -> +1
    torch.testing.assert_close(out[CAM], torch.ones(1, 3, IMG, IMG))  # (0.75 - 0.5) / 0.25
    act = post(torch.ones(1, ACTION_DIM))
    torch.testing.assert_close(act, fm[ACT]["max"][None])


def test_config_validation_delta_indices_and_presets(fm_dirs):
    cfg = small_cfg(fm_dirs[False], world_model="latent", horizon=3)
    assert cfg.observation_delta_indices == [0, 1, 2, 3]
    assert cfg.action_delta_indices == cfg.reward_delta_indices == [0, 1, 2]
    cfg = small_cfg(fm_dirs[False], world_model="state", horizon=3)
    assert cfg.observation_delta_indices == [0, 1] and cfg.action_delta_indices == [0]
    assert cfg.input_features == {STATE: PolicyFeature(FeatureType.STATE, (D_S,))}
    sched = cfg.get_scheduler_preset()
    assert (sched.peak_lr, sched.decay_lr, sched.num_decay_steps) == (3e-4, 1e-5, 100_000)  # the defaults
    pc, ycb = FlowMPCConfig.pickcube(device="cpu"), FlowMPCConfig.picksingleycb(device="cpu")
    assert (pc.world_model, pc.horizon, pc.hidden_dim, pc.num_layers) == ("state", 1, 512, 2)
    assert (ycb.world_model, ycb.horizon, ycb.hidden_dim, ycb.num_layers) == ("latent", 3, 384, 2)
    assert (pc.num_samples, pc.num_fm_samples) == (512, 24)
    for bad, msg in [
        ({"mode": "x"}, "mode='x'"),
        ({"num_elites": 64, "num_samples": 32}, "num_elites=64"),
        ({"gamma": 1.5}, "gamma=1.5"),
        ({"world_model": "pixels"}, "world_model='pixels'"),
        ({"rerank_top_k": 9}, r"rerank_top_k=9, num_fm_samples=8: need 1 <= rerank_top_k <= num_fm_samples"),
        ({"rerank_top_k": 0}, "rerank_top_k=0"),
        ({"rerank_pool": 9}, r"rerank_pool=9, rerank_top_k=1, num_fm_samples=8: need rerank_top_k <= "),
        ({"rerank_pool": 2, "rerank_top_k": 3}, "rerank_pool=2, rerank_top_k=3.*fix --policy.rerank_pool"),
        ({"rerank_pool": -1}, "rerank_pool=-1"),
        ({"rerank_score": "v"}, r"rerank_score='v': must be one of \('j', 'q', 'preference', 'consensus'\)"),
        ({"rerank_score": "preference"}, r"rerank_score='preference', rerank_preference=None: needs the "
         "weights: use a checkpoint written by benchmarks/fit_chunk_preference.py; fix "
         "--policy.rerank_score / --policy.rerank_preference"),
        ({"rerank_chunks": -1}, "rerank_chunks=-1: must be >= 0"),
    ]:
        with pytest.raises(ValueError, match=msg):
            small_cfg(fm_dirs[False], **bad)
    with pytest.raises(ValueError, match="fm_policy_path"):
        FlowMPCConfig(device="cpu").validate_features()
    with pytest.raises(ValueError, match="not a readable FM checkpoint"):
        FlowMPCConfig(device="cpu", fm_policy_path=str(fm_dirs[False] / "missing"))
    with pytest.raises(ValueError, match="planned actions"):
        FlowMPCPolicy(small_cfg(fm_dirs[False], horizon=6))  # FM chunks have 4 steps


def test_forward_maps_done_and_padding_to_the_world_model(fm_dirs):
    policy = FlowMPCPolicy(small_cfg(fm_dirs[False], world_model="latent", horizon=2))
    batch = make_batch(2, with_camera=False)
    batch["observation.state_is_pad"][2, 2] = True  # sample 2: the episode ends after step 1
    batch["action_is_pad"][3, 1] = True  # sample 3: the second action is padding
    seen = {}

    def capture(x, action, reward, done, valid, next_valid, value_valid):
        seen.update(x=x, reward=reward, done=done, valid=valid, next_valid=next_valid,
                    value_valid=value_valid)
        return x.sum() * 0, {}

    policy.world_model.loss = capture
    policy.forward(batch)
    assert seen["x"].shape == (B, 3, D_S) and seen["reward"].shape == (B, 2)
    # Default: next.done is a time-limit end, so nothing is terminal; the transition without x_{t+1}
    # (sample 2, step 1) is left out of the Q loss instead.
    assert not seen["done"].any()
    assert seen["next_valid"].tolist() == [[True, True], [True, True], [True, False], [True, True]]
    assert seen["valid"].tolist() == [[True, True], [True, True], [True, True], [True, False]]
    assert seen["value_valid"].tolist() == [[True, True], [True, True], [True, False], [True, False]]
    terminal = FlowMPCPolicy(small_cfg(fm_dirs[False], world_model="latent", horizon=2,
                                       done_is_terminal=True))
    terminal.world_model.loss = capture
    terminal.forward(batch)
    assert seen["done"].tolist() == [[False, False], [True, False], [False, False], [False, False]]
    assert torch.equal(seen["value_valid"], seen["valid"])


@pytest.mark.parametrize(
    "name,expected",
    [
        ("flowmpc_pickcube_paper.json", ("state", 1, 512, 24)),
        ("flowmpc_picksingleycb_paper.json", ("latent", 3, 384, 24)),
        ("flowmpc_pickcube_cpu.json", ("state", 1, 256, 24)),
    ],
)
def test_config_files_parse_as_lerobot_train_configs(name, expected):
    from pathlib import Path

    import draccus

    from lerobot.configs.train import TrainPipelineConfig

    path = Path(__file__).resolve().parents[1] / "configs" / name
    with draccus.config_type("json"):
        cfg = draccus.parse(TrainPipelineConfig, str(path), args=["--policy.device=cpu"])
    pol = cfg.policy
    assert isinstance(pol, FlowMPCConfig)
    assert (pol.world_model, pol.horizon, pol.hidden_dim, pol.num_fm_samples) == expected


def test_model_states_are_clipped_and_batch_untouched(fm_dirs):
    policy = FlowMPCPolicy(small_cfg(fm_dirs[False], state_clip=2.0))
    batch = make_batch(1, with_camera=False)
    batch[STATE][0, 0, 0] = 80.0  # off-data state (normalized), e.g. a tilted gripper
    batch[STATE][1, 1, 2] = -300.0
    before = batch[STATE].clone()
    x = policy.model_states(batch)  # (B, 2, Dx)
    assert x[0, 0, 0].item() == 2.0 and x[1, 1, 2].item() == -2.0
    inside = before.abs() <= 2.0
    assert torch.equal(x[inside], before[inside])  # in-range entries pass through unchanged
    assert torch.equal(batch[STATE], before)  # the caller's batch is not modified
    unclipped = FlowMPCPolicy(small_cfg(fm_dirs[False], state_clip=0.0)).model_states(batch)
    assert unclipped[1, 1, 2].item() == -300.0
    with pytest.raises(ValueError, match="state_clip"):
        small_cfg(fm_dirs[False], state_clip=-1.0)


def test_rerank_executes_the_best_fm_chunk_open_loop(fm_dirs):
    policy = FlowMPCPolicy(small_cfg(fm_dirs[False], mode="rerank", num_fm_samples=5)).eval()
    n = policy.fm_config.n_action_steps
    g = torch.Generator().manual_seed(0)
    chunks = torch.rand(2, 5, policy.fm_config.horizon, ACTION_DIM, generator=g) * 2 - 1  # (B, K_pi, Hf, A)
    chunks[:, 0, 0, 0], chunks[:, 0, 1:n, 0] = 0.99, -1.0  # best first action, poor afterwards
    chunks[:, 1, :n, 0] = 0.9  # best over the n executed actions
    calls = []

    def fixed_chunks(batch, num_samples, generator=None, z_viz=None):
        calls.append(num_samples)
        return chunks

    policy.fm.sample_action_chunks = fixed_chunks
    # Toy values: J of chunk k = its first action's first coordinate -> the best chunk is known.
    policy.world_model.reward = lambda z, a: torch.logit((a[..., 0] + 1) / 2, eps=1e-6)
    policy.world_model.q = lambda z, a: torch.zeros(2, *z.shape[:-1])
    best = chunks[:, :, 0, 0].argmax(1)  # (B,)
    actions = [policy.select_action(obs(False, seed=i)) for i in range(n + 1)]
    assert calls == [5, 5]  # one FM call per executed chunk
    for t in range(n):
        torch.testing.assert_close(actions[t], chunks[torch.arange(2), best, t], atol=1e-6, rtol=0)
    policy.reset()
    assert len(policy._queue) == 0
    # rerank_horizon=0 scores the n executed actions: toy reward on each action's first coordinate,
    # identity dynamics, so J = sum over the first n actions and the best chunk is known again.
    policy.config.rerank_horizon = 0
    policy.world_model.next = lambda z, a: z
    calls.clear()
    best_n = chunks[:, :, :n, 0].add(1).div(2).sum(-1).argmax(1)  # (B,)
    assert best.tolist() == [0, 0] and best_n.tolist() == [1, 1]
    a0 = policy.select_action(obs(False))
    torch.testing.assert_close(a0, chunks[torch.arange(2), best_n, 0], atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="rerank"):
        small_cfg(fm_dirs[False], mode="rerank", num_fm_samples=0)


def test_rerank_by_q_for_the_first_chunks_then_the_fms_own_draw(fm_dirs):
    policy = FlowMPCPolicy(small_cfg(fm_dirs[False], mode="rerank", num_fm_samples=5, rerank_score="q",
                                     rerank_chunks=1)).eval()
    n = policy.fm_config.n_action_steps
    g = torch.Generator().manual_seed(0)
    draws = [torch.rand(2, k, policy.fm_config.horizon, ACTION_DIM, generator=g) * 2 - 1 for k in (5, 1, 5)]
    calls = []

    def fixed_chunks(batch, num_samples, generator=None, z_viz=None):
        calls.append(num_samples)
        return draws[len(calls) - 1]

    policy.fm.sample_action_chunks = fixed_chunks
    policy.world_model.q = lambda z, a: torch.stack([a[..., 1], a[..., 1] + 1])  # Q_min: a_0's 2nd entry
    policy.world_model.reward = lambda z, a: torch.full(a.shape[:-1], float("nan"))  # J would be NaN: unused
    actions = torch.stack([policy.select_action(obs(False, seed=i)) for i in range(2 * n)])  # (2n, B, A)
    best = draws[0][:, :, 0, 1].argmax(1)  # (B,): the chunk whose first action has the highest Q
    torch.testing.assert_close(actions[:n], draws[0][torch.arange(2), best, :n].transpose(0, 1), atol=1e-6,
                               rtol=0)
    torch.testing.assert_close(actions[n:], draws[1][:, 0, :n].transpose(0, 1), atol=1e-6, rtol=0)
    assert calls == [5, 1]  # K_pi proposals for the ranked chunk, then the FM's single draw
    policy.reset()  # a new episode: its first chunk is ranked again
    policy.select_action(obs(False))
    assert calls == [5, 1, 5]


def test_rerank_by_a_fitted_preference_round_trips_and_checks_its_shape(fm_dirs, tmp_path):
    hf = FlowMPCPolicy(small_cfg(fm_dirs[False])).fm_config.horizon
    weights = torch.zeros(2, ACTION_DIM)
    weights[1, 2] = 1.0  # the chunk whose 2nd action's 3rd coordinate lies highest above the others wins
    cfg = small_cfg(fm_dirs[False], mode="rerank", num_fm_samples=5, rerank_score="preference",
                    rerank_preference=weights.flatten().tolist())
    policy = FlowMPCPolicy(cfg).eval()
    chunks = torch.rand(2, 5, hf, ACTION_DIM, generator=torch.Generator().manual_seed(0)) * 2 - 1
    policy.fm.sample_action_chunks = lambda batch, num_samples, generator=None, z_viz=None: chunks
    policy.world_model.q = policy.world_model.reward = None  # the preference reads no world model
    best = chunks[:, :, 1, 2].argmax(1)  # (B,)
    torch.testing.assert_close(policy.select_action(obs(False)), chunks[torch.arange(2), best, 0], atol=0,
                               rtol=0)
    FlowMPCPolicy(cfg).save_pretrained(tmp_path / "ckpt")
    loaded = FlowMPCPolicy.from_pretrained(tmp_path / "ckpt")
    assert torch.equal(loaded.preference, weights) and "preference" not in loaded.state_dict()
    assert loaded.config.rerank_preference == weights.flatten().tolist()
    for n_weights in (ACTION_DIM + 1, ACTION_DIM * (hf + 1)):  # not n x A; n past the FM horizon
        with pytest.raises(ValueError, match=f"rerank_preference has {n_weights} weights: need n x 4"):
            FlowMPCPolicy(small_cfg(fm_dirs[False], rerank_preference=[0.0] * n_weights))


def test_trust_radius_zero_executes_the_fm_chunks_as_the_fm_does(fm_dirs):
    policy = FlowMPCPolicy(small_cfg(fm_dirs[False], mode="flowmpc", num_fm_samples=5,
                                     trust_radius=0.0)).eval()
    n, hf = policy.fm_config.n_action_steps, policy.fm_config.horizon
    g = torch.Generator().manual_seed(0)
    draws = [torch.rand(2, 5, hf, ACTION_DIM, generator=g) * 2 - 1 for _ in range(2 * n)]  # one per step

    calls = []

    def fixed_chunks(batch, num_samples, generator=None, z_viz=None):
        calls.append(num_samples)
        return draws[len(calls) - 1]

    policy.fm.sample_action_chunks = fixed_chunks
    actions = [policy.select_action(obs(False, seed=i)) for i in range(2 * n)]
    assert calls == [5] * (2 * n)  # the paper's planner samples fresh proposals every step
    # The FM's own schedule: chunk 0 of the first draw for n steps, then chunk 0 of draw n.
    for t in range(2 * n):
        start = 0 if t < n else n
        torch.testing.assert_close(actions[t], draws[start][:, 0, t - start], atol=0, rtol=0)
    policy.reset()
    assert policy._anchor is None and policy._anchor_step == 0


def test_anchor_choice_rerank_centres_the_trust_region_on_reranks_chunk(fm_dirs):
    """With anchor_choice=rerank the planner's anchor is the chunk rerank would execute (here by Q, for the
    first chunk), the FM's own draw after it; trust_radius=0 executes the anchor exactly."""
    policy = FlowMPCPolicy(small_cfg(fm_dirs[False], mode="flowmpc", num_fm_samples=5, trust_radius=0.0,
                                     anchor_choice="rerank", rerank_score="q", rerank_chunks=1)).eval()
    n, hf = policy.fm_config.n_action_steps, policy.fm_config.horizon
    g = torch.Generator().manual_seed(0)
    draws = [torch.rand(2, 5, hf, ACTION_DIM, generator=g) * 2 - 1 for _ in range(2 * n)]  # one per step
    policy.fm.sample_action_chunks = lambda batch, num_samples, generator=None, z_viz=None: draws.pop(0)
    first, second = draws[0], draws[n]
    policy.world_model.q = lambda z, a: torch.stack([a[..., 1], a[..., 1] + 1])  # Q_min: a_0's 2nd entry
    actions = torch.stack([policy.select_action(obs(False, seed=i)) for i in range(2 * n)])  # (2n, B, A)
    best = first[:, :, 0, 1].argmax(1)  # (B,): the chunk whose first action has the highest Q
    assert not torch.equal(best, torch.zeros(2, dtype=torch.long))  # not the FM's own draw (chunk 0)
    torch.testing.assert_close(actions[:n], first[torch.arange(2), best, :n].transpose(0, 1), atol=0, rtol=0)
    torch.testing.assert_close(actions[n:], second[:, 0, :n].transpose(0, 1), atol=0, rtol=0)
    assert policy._chunks_ranked == 1
    policy.reset()
    assert (policy._anchor, policy._chunks_ranked) == (None, 0)
    with pytest.raises(ValueError, match="anchor_choice='rerank'.*the anchor is only used by a constraint"):
        small_cfg(fm_dirs[False], mode="flowmpc", anchor_choice="rerank")
    with pytest.raises(ValueError, match="anchor_choice='best'.*must be one of"):
        small_cfg(fm_dirs[False], anchor_choice="best")


@pytest.mark.parametrize("mode", ["rerank", "flowmpc"])
def test_consensus_executes_the_medoid_of_the_fm_chunks(fm_dirs, mode):
    """rerank_score=consensus over the executed actions (rerank_horizon=0): rerank mode executes, and the
    planner with trust_radius=0 anchored on it (anchor_choice=rerank) executes, the proposals' medoid chunk at
    every chunk boundary; rerank mode reads no world model for it."""
    kw = dict(mode=mode, num_fm_samples=5, rerank_score="consensus", rerank_horizon=0)
    if mode == "flowmpc":
        kw.update(trust_radius=0.0, anchor_choice="rerank")
    policy = FlowMPCPolicy(small_cfg(fm_dirs[False], **kw)).eval()
    n, hf = policy.fm_config.n_action_steps, policy.fm_config.horizon
    g = torch.Generator().manual_seed(4)
    draws = [torch.rand(2, 5, hf, ACTION_DIM, generator=g) * 2 - 1 for _ in range(2 * n)]
    boundaries = [draws[0], draws[1 if mode == "rerank" else n]]  # rerank: a draw a chunk, flowmpc a step
    policy.fm.sample_action_chunks = lambda batch, num_samples, generator=None, z_viz=None: draws.pop(0)
    if mode == "rerank":
        policy.world_model.encode = policy.world_model.q = policy.world_model.reward = None
    actions = torch.stack([policy.select_action(obs(False, seed=i)) for i in range(2 * n)])  # (2n, B, A)
    def medoid(chunks, length):  # (B, K_pi, Hf, A) -> (B,): the medoid over the first `length` actions
        flat = chunks[:, :, :length].flatten(2)  # (B, K_pi, length*A)
        return torch.cdist(flat, flat).sum(2).argmin(1)

    for c, chunks in enumerate(boundaries):
        best = medoid(chunks, n)  # (B,)
        assert best.tolist() != [0, 0]  # not the FM's own first draw
        expected = chunks[torch.arange(2), best, :n].transpose(0, 1)  # (n, B, A)
        torch.testing.assert_close(actions[c * n:(c + 1) * n], expected, atol=0, rtol=0)
    # the seed makes the executed part (n actions) tell apart from the first action and the whole chunk
    for other in (1, hf):
        assert any(not torch.equal(medoid(ch, n), medoid(ch, other)) for ch in boundaries)


def test_rerank_pool_ranks_by_q_among_the_most_typical_chunks(fm_dirs):
    policy = FlowMPCPolicy(small_cfg(fm_dirs[False], mode="rerank", num_fm_samples=5, rerank_score="q",
                                     rerank_horizon=0, rerank_pool=2)).eval()
    n, hf = policy.fm_config.n_action_steps, policy.fm_config.horizon
    chunks = torch.rand(2, 5, hf, ACTION_DIM, generator=torch.Generator().manual_seed(2)) * 2 - 1
    policy.fm.sample_action_chunks = lambda batch, num_samples, generator=None, z_viz=None: chunks
    policy.world_model.q = lambda z, a: torch.stack([a[..., 1], a[..., 1] + 1])  # Q_min: a_0's 2nd entry
    rows = torch.arange(2)

    def pooled_best(length):  # (B,): Q's choice among the 2 most typical chunks over `length` actions
        flat = chunks[:, :, :length].flatten(2)  # (B, K_pi, length*A)
        typical = torch.cdist(flat, flat).sum(2).topk(2, dim=1, largest=False).indices  # (B, 2)
        return typical[rows[:, None], chunks[rows[:, None], typical, 0, 1].argmax(1, keepdim=True)][:, 0]

    best = pooled_best(n)  # (B,)
    assert (best != chunks[:, :, 0, 1].argmax(1)).all()  # in both envs not Q's choice among all five
    assert not torch.equal(best, pooled_best(1)) and not torch.equal(best, pooled_best(hf))  # n actions count
    torch.testing.assert_close(policy.select_action(obs(False)), chunks[rows, best, 0], atol=0, rtol=0)


@pytest.mark.parametrize("mode", ["rerank", "flowmpc"])
@pytest.mark.parametrize("at", ["mid_chunk", "chunk_boundary"])
def test_another_number_of_envs_without_reset_is_a_new_start(fm_dirs, mode, at):
    """A batch of 3 envs after some steps for 2 (mid-chunk or at a chunk boundary, no reset()) is planned as
    by a fresh policy: its first chunk ranked again (rerank_chunks=1), its history its own frames only."""
    kw = dict(mode=mode, num_fm_samples=5, rerank_score="q", rerank_chunks=1)
    if mode == "flowmpc":
        kw.update(trust_radius=0.0, anchor_choice="rerank")
    used, fresh = (FlowMPCPolicy(small_cfg(fm_dirs[False], **kw)).eval() for _ in range(2))
    n, hf = used.fm_config.n_action_steps, used.fm_config.horizon  # n = 2
    steps_before = 1 if at == "mid_chunk" else n
    g = torch.Generator().manual_seed(0)
    calls = 1 if mode == "rerank" else steps_before  # FM draws before the switch: rerank draws once a chunk
    two = [torch.rand(2, 5, hf, ACTION_DIM, generator=g) * 2 - 1 for _ in range(calls)]
    three = torch.rand(3, 5, hf, ACTION_DIM, generator=g) * 2 - 1
    histories = {}
    for policy, draws in ((used, [*two, three]), (fresh, [three])):
        policy.world_model.q = lambda z, a: torch.stack([a[..., 1], a[..., 1] + 1])  # Q_min: a_0's 2nd entry

        def sample(batch, num_samples, generator=None, z_viz=None, draws=draws, policy=policy):
            histories[id(policy)] = batch[STATE]  # (B, n_obs_steps, Ds): the frames the FM conditions on
            return draws.pop(0)

        policy.fm.sample_action_chunks = sample
    for i in range(steps_before):
        used.select_action(obs(False, seed=i))
    frame = {STATE: torch.rand(3, D_S, generator=g) * 2 - 1}
    action = used.select_action(frame)
    best = three[:, :, 0, 1].argmax(1)  # (3,): the chunk Q ranks first, not the FM's own draw
    assert not torch.equal(best, torch.zeros(3, dtype=torch.long))
    torch.testing.assert_close(action, three[torch.arange(3), best, 0], atol=0, rtol=0)
    torch.testing.assert_close(action, fresh.select_action(frame), atol=0, rtol=0)
    torch.testing.assert_close(histories[id(used)], histories[id(fresh)], atol=0, rtol=0)
    assert used._chunks_ranked == fresh._chunks_ranked == 1


def test_flowmpc_encodes_and_saves_through_the_fms_ema(fm_checkpoint, tmp_path):
    """On an FM with an EMA, FlowMPC's z_viz (training mode included: the FM stays in eval mode) is the EMA
    encoder's, the latent cache's hash names that encoder, and FlowMPC's checkpoint keeps the EMA exactly."""
    from lerobot_flowmpc.policies.flow_matching.modeling_flow_matching import FlowMatchingPolicy
    from lerobot_flowmpc.policies.flowmpc.latent_cache import encoder_hash

    fm_dir = tmp_path / "fm"
    shutil.copytree(fm_checkpoint(state_dim=D_S, with_camera=True, ema_decay=0.9), fm_dir)
    fm = FlowMatchingPolicy.from_pretrained(fm_dir)
    plain_hash = encoder_hash(fm)  # the EMA still equals the trained weights
    with torch.no_grad():
        for p in fm.ema["rgb_encoder"].parameters():
            p.add_(0.1)  # the average now elsewhere than the trained encoder
    fm.save_pretrained(fm_dir)
    policy = FlowMPCPolicy(small_cfg(fm_dir)).train()
    frames = {STATE: torch.rand(2, 1, D_S), CAM: torch.randn(2, 1, 3, IMG, IMG)}
    z = policy.encode_viz(frames)  # (2, 1, viz_dim)
    fm.eval()
    torch.testing.assert_close(z, fm.encode_observations(frames), rtol=0, atol=0)
    fm.ema = None  # the same policy sampling with its trained weights
    assert not torch.allclose(z, fm.encode_observations(frames))
    assert encoder_hash(policy.fm) != plain_hash == encoder_hash(fm)  # a trained encoder's cache is refused
    policy.save_pretrained(tmp_path / "flowmpc")
    loaded = FlowMPCPolicy.from_pretrained(tmp_path / "flowmpc")
    assert any(k.startswith("fm.ema.") for k in loaded.state_dict())
    for name, value in policy.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[name], value, rtol=0, atol=0)
