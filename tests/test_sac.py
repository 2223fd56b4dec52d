"""Tests for the SAC expert: math pieces with exact answers, a short training run, resume, load, bad input."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from lerobot_flowmpc.experts import sac
from lerobot_flowmpc.experts.sac import (
    CriticEnsemble,
    RunningMeanStd,
    SACAgent,
    SACConfig,
    SACEnvConfig,
    SACEvalConfig,
    SACExpert,
    TanhGaussianActor,
    TransitionBuffer,
    train,
)
from lerobot_flowmpc.layers import EnsembleLayerNorm, EnsembleLinear

OBS_DIM, ACT_DIM = 42, 4  # PickCube-v1 obs_mode="state", pd_ee_delta_pos


def tiny_config(out: Path, **overrides) -> SACConfig:
    """A run of a few hundred env steps with small networks (fast on 2 CPU cores)."""
    env = {"task": "PickCube-v1", "control_mode": "pd_ee_delta_pos"}
    env.update({k: overrides.pop(k) for k in ("task", "control_mode") if k in overrides})
    kw = dict(n_envs=2, total_steps=200,
              learning_starts=100, batch_size=32, hidden_dims=(32, 32), utd_ratio=0.5, buffer_size=10_000,
              eval_freq=0, eval=SACEvalConfig(n_episodes=2), save_freq=100, output_dir=str(out),
              progress=False, device="cpu", seed=3)
    kw.update(overrides)
    return SACConfig(env=SACEnvConfig(**env), **kw)


# ------------------------------------------------------------------------------------------------ math


def test_tanh_gaussian_log_prob_matches_torch_distributions():
    torch.manual_seed(0)
    low, high = np.array([-1.0, -2.0, 0.0]), np.array([1.0, 2.0, 4.0])
    actor = TanhGaussianActor(5, 3, (16,), -5.0, 2.0, low, high)
    obs = torch.randn(64, 5)
    g = torch.Generator().manual_seed(1)
    action, logp = actor.sample(obs, g)
    mean, log_std = actor._dist_params(obs)
    # Reference in float64: same noise, Normal log-density of u minus
    # log|da/du| = log(scale * (1 - tanh^2 u)).
    eps = torch.randn(mean.shape, generator=torch.Generator().manual_seed(1))
    u = (mean + log_std.exp() * eps).double()
    normal = torch.distributions.Normal(mean.double(), log_std.exp().double())
    ref = (normal.log_prob(u) - torch.log(actor.action_scale.double() * (1 - torch.tanh(u) ** 2))).sum(-1)
    torch.testing.assert_close(logp.double(), ref, atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(action, (torch.tanh(u) * actor.action_scale + actor.action_bias).float())
    assert torch.all(action >= torch.as_tensor(low, dtype=torch.float32))
    assert torch.all(action <= torch.as_tensor(high, dtype=torch.float32))
    # Deterministic action is the squashed mean, exactly.
    torch.testing.assert_close(actor.deterministic(obs),
                               torch.tanh(mean) * actor.action_scale + actor.action_bias,
                               atol=0, rtol=0)


def test_log_std_squashing_stays_in_bounds():
    actor = TanhGaussianActor(3, 2, (8,), -5.0, 2.0, -np.ones(2), np.ones(2))
    with torch.no_grad():
        actor.net[-1].bias.fill_(1e4)  # huge pre-activations
    _, log_std = actor._dist_params(torch.zeros(1, 3))
    assert torch.all(log_std <= 2.0) and torch.all(log_std >= -5.0)


def test_ensemble_linear_and_critic_equal_per_member_loop():
    torch.manual_seed(0)
    layer = EnsembleLinear(3, 7, 5)
    x = torch.randn(3, 11, 7)
    loop = torch.stack([x[i] @ layer.weight[i] + layer.bias[i] for i in range(3)])
    torch.testing.assert_close(layer(x), loop, atol=1e-6, rtol=1e-6)

    critic = CriticEnsemble(6, 2, (16, 16), num_q=4, layer_norm=True)
    obs, act = torch.randn(9, 6), torch.randn(9, 2)
    q = critic(obs, act)
    assert q.shape == (4, 9)
    # Member i computed alone (its own weights, LayerNorm affine) equals row i of the batched result.
    for i in range(4):
        h = torch.cat([obs, act], -1)
        for mod in critic.net:
            if isinstance(mod, EnsembleLinear):
                h = h @ mod.weight[i] + mod.bias[i]
            elif isinstance(mod, EnsembleLayerNorm):
                h = torch.nn.functional.layer_norm(h, (mod.dim,), mod.weight[i, 0], mod.bias[i, 0])
            else:
                h = mod(h)
        torch.testing.assert_close(q[i], h.squeeze(-1), atol=1e-5, rtol=1e-5)


def test_running_mean_std_matches_numpy():
    rms = RunningMeanStd(3, enabled=True)
    rng = np.random.default_rng(0)
    chunks = [rng.normal(2.0, 3.0, size=(n, 3)) for n in (5, 17, 40)]
    for c in chunks:
        rms.update(torch.as_tensor(c, dtype=torch.float32))
    allx = np.concatenate(chunks)
    np.testing.assert_allclose(rms.mean.numpy(), allx.mean(0), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(rms.var.numpy(), allx.var(0), rtol=1e-3)
    off = RunningMeanStd(3, enabled=False)
    x = torch.randn(4, 3)
    assert torch.equal(off(x), x)


def test_replay_buffer_wraps_and_round_trips():
    buf = TransitionBuffer(5, 2, 1, torch.device("cpu"))
    for start in (0, 3, 6):  # 9 transitions into capacity 5: keeps 4..8
        n = 3
        v = torch.arange(start, start + n, dtype=torch.float32)
        buf.add(obs=v[:, None].repeat(1, 2), next_obs=v[:, None].repeat(1, 2) + 1, action=v[:, None],
                reward=v, stop_bootstrap=torch.zeros(n))
    assert buf.size == 5
    st = buf.state_tensors()
    assert st["replay.reward"].tolist() == [4.0, 5.0, 6.0, 7.0, 8.0]  # oldest first
    other = TransitionBuffer(5, 2, 1, torch.device("cpu"))
    other.load_state_tensors(st)
    assert other.size == 5 and other.pos == 0
    assert sorted(other.data["reward"].tolist()) == [4.0, 5.0, 6.0, 7.0, 8.0]
    g = torch.Generator().manual_seed(0)
    batch = other.sample(64, g)
    assert torch.equal(batch["next_obs"], batch["obs"] + 1)  # rows stay aligned


def test_target_ema_and_update_counts():
    cfg = SACConfig(hidden_dims=(16,), num_q=2, tau=0.25, target_update_every=1, batch_size=8)
    agent = SACAgent(cfg, 3, 2, -np.ones(2), np.ones(2))
    before_t = [p.clone() for p in agent.critic_target.parameters()]
    g = torch.Generator().manual_seed(0)
    batch = {"obs": torch.randn(8, 3), "next_obs": torch.randn(8, 3), "action": torch.rand(8, 2) * 2 - 1,
             "reward": torch.rand(8), "stop_bootstrap": torch.zeros(8)}
    info = agent.update(batch, g)
    after = list(agent.critic.parameters())
    for p_t, old_t, p in zip(agent.critic_target.parameters(), before_t, after, strict=True):
        torch.testing.assert_close(p_t, 0.75 * old_t + 0.25 * p, atol=1e-6, rtol=1e-6)
    assert agent.num_updates == 1 and {"critic_loss", "actor_loss", "alpha"} <= info.keys()
    assert math.isclose(info["alpha"], 0.2, rel_tol=1e-6)  # the alpha used is the pre-update value


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="sim_backend"):
        SACEnvConfig(sim_backend="tpu")
    with pytest.raises(ValueError, match="gamma"):
        SACConfig(gamma=1.0)
    with pytest.raises(ValueError, match="n_envs must be >= 1, got 0"):
        SACConfig(n_envs=0)
    with pytest.raises(ValueError, match="log_std_min"):
        SACConfig(log_std_min=3.0)


# ------------------------------------------------------------------------------------------------ runs


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sac") / "run"
    result = train(tiny_config(out))
    assert result["env_steps"] == 200
    return out


def test_smoke_run_writes_checkpoint(trained_run: Path):
    last = trained_run / "checkpoints" / "last"
    for name in (sac.MODEL_FILE, sac.TRAIN_STATE_FILE, sac.META_FILE):
        assert (last / name).is_file()
    meta = json.loads((last / sac.META_FILE).read_text())
    assert meta["counters"]["env_steps"] == 200
    # Updates start at step 100 (learning_starts) and each 2-env iteration then adds utd * 2 = 1 update:
    # iterations that end at steps 100, 102, ..., 200 -> 51 updates.
    assert meta["counters"]["num_updates"] == 51
    assert meta["env"]["obs_dim"] == OBS_DIM and meta["env"]["action_dim"] == ACT_DIM
    ts = load_file(str(last / sac.TRAIN_STATE_FILE))
    assert ts["replay.obs"].shape == (200, OBS_DIM)
    records = [json.loads(line) for line in (trained_run / "metrics.jsonl").read_text().splitlines()]
    evals = [r for r in records if r["type"] == "eval"]
    assert evals and evals[-1]["env_steps"] == 200 and evals[-1]["episodes"] == 2
    # the logged evaluation is that of the saved policy: re-running it on the same seeds gives the same
    # numbers (deterministic actions, CPU physics)
    again = sac.evaluate_expert(SACExpert.load(trained_run).act, "PickCube-v1", "pd_ee_delta_pos",
                         seeds=[1_000_000, 1_000_001], num_envs=2)  # as in training
    assert evals[-1]["success_once"] == float(again["success_once"].mean())
    assert evals[-1]["success_at_end"] == float(again["success_at_end"].mean())
    assert evals[-1]["return"] == float(again["return"].mean())
    assert (trained_run / "checkpoints" / f"{200:09d}" / sac.MODEL_FILE).is_file()


def test_expert_load_shapes_bounds_determinism(trained_run: Path):
    expert = SACExpert.load(trained_run)
    expert.reset()
    expert.reset(env_ids=[0, 2])
    assert (expert.env_id, expert.control_mode, expert.obs_dim, expert.action_dim) == (
        "PickCube-v1", "pd_ee_delta_pos", OBS_DIM, ACT_DIM)
    states = np.random.default_rng(0).normal(size=(7, OBS_DIM)).astype(np.float32) * 3
    a1, a2 = expert.act(states), expert.act(states)
    assert a1.shape == (7, ACT_DIM) and a1.dtype == np.float32
    assert np.all(a1 >= -1.0) and np.all(a1 <= 1.0)
    np.testing.assert_array_equal(a1, a2)  # deterministic mean action
    loop = np.concatenate([expert.act(states[i:i + 1]) for i in range(7)])
    np.testing.assert_allclose(a1, loop, atol=1e-6)  # vectorised == loop
    # Loaded weights equal the saved tensors exactly.
    saved = load_file(str(trained_run / "checkpoints" / "last" / sac.MODEL_FILE))
    for k, v in expert.agent.state_dict().items():
        assert torch.equal(v, saved[f"agent.{k}"]), k


def test_expert_acts_on_real_maniskill_state(trained_run: Path):
    expert = SACExpert.load(trained_run / "checkpoints" / "last")
    env = sac.make_sac_state_env("PickCube-v1", "pd_ee_delta_pos", "normalized_dense", "cpu", 1)
    try:
        obs, _ = env.reset(seed=0)
        action = expert.act(obs.numpy())
        assert action.shape == (1, ACT_DIM)
        next_obs, *_ = env.step(torch.as_tensor(action))  # accepted by the env's action space
        assert next_obs.shape == (1, OBS_DIM) and not torch.equal(next_obs, obs)  # and the arm moved
    finally:
        env.close()


def test_expert_runs_inside_lerobot_maniskill_env_with_privileged_state(trained_run: Path):
    """`environment_state` of the rgb `maniskill` env is exactly the flat state the expert was trained on."""
    from lerobot_flowmpc.envs.configuration_maniskill import ManiSkillEnvConfig
    from lerobot_flowmpc.envs.maniskill import ManiSkillLeRobotEnv

    expert = SACExpert.load(trained_run)
    cfg = ManiSkillEnvConfig(task="PickCube-v1", obs_mode="rgb", privileged_state=True, render=False,
                             camera_width=64, camera_height=64)
    lr_env = ManiSkillLeRobotEnv(cfg)
    ms_env = sac.make_sac_state_env("PickCube-v1", "pd_ee_delta_pos", "normalized_dense", "cpu", 1)
    try:
        obs, _ = lr_env.reset(seed=11)
        state, _ = ms_env.reset(seed=11)
        np.testing.assert_array_equal(obs["environment_state"], state.numpy()[0])
        for _ in range(3):
            action = expert.act(obs["environment_state"][None])  # (1, D_priv) -> (1, A)
            obs, *_ = lr_env.step(action[0])
            state, *_ = ms_env.step(torch.as_tensor(action))
            np.testing.assert_allclose(obs["environment_state"], state.numpy()[0], atol=1e-6)
    finally:
        lr_env.close()
        ms_env.close()


def test_resume_continues_counters_and_buffer(trained_run: Path, tmp_path: Path):
    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    result = train(tiny_config(run, total_steps=300, resume=True))
    meta = json.loads((run / "checkpoints" / "last" / sac.META_FILE).read_text())
    assert result["env_steps"] == meta["counters"]["env_steps"] == 300
    assert meta["counters"]["num_updates"] == 51 + 50  # one update per iteration after step 200
    ts = load_file(str(run / "checkpoints" / "last" / sac.TRAIN_STATE_FILE))
    assert ts["replay.obs"].shape == (300, OBS_DIM)  # buffer restored, then extended
    old = load_file(str(trained_run / "checkpoints" / "last" / sac.TRAIN_STATE_FILE))
    assert torch.equal(ts["replay.obs"][:200], old["replay.obs"])


# ------------------------------------------------------------------------------------------------ bad input


def test_missing_checkpoint_errors(tmp_path: Path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        SACExpert.load(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="has no sac.json"):
        SACExpert.load(tmp_path / "empty")
    with pytest.raises(FileNotFoundError, match="--resume given but"):
        train(tiny_config(tmp_path / "fresh", resume=True))


def test_wrong_env_and_wrong_shapes(trained_run: Path, tmp_path: Path):
    expert = SACExpert.load(trained_run)
    with pytest.raises(ValueError, match=r"shape \(N, 42\)"):
        expert.act(np.zeros((3, 10), dtype=np.float32))
    with pytest.raises(ValueError, match=r"shape \(N, 42\)"):
        expert.act(np.zeros(OBS_DIM, dtype=np.float32))
    with pytest.raises(ValueError, match="trained on PickCube-v1"):
        expert.check_env("PushCube-v1", "pd_ee_delta_pos")
    expert.check_env("PickCube-v1", "pd_ee_delta_pos")
    with pytest.raises(ValueError, match="unknown ManiSkill env id 'NoSuchTask-v9'"):
        train(tiny_config(tmp_path / "bad", task="NoSuchTask-v9"))
    assert not (tmp_path / "bad").exists()
    with pytest.raises(ValueError, match="control_mode='no_such_mode'"):
        train(tiny_config(tmp_path / "bad2", control_mode="no_such_mode"))

    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    before = (run / "checkpoints" / "last" / sac.MODEL_FILE).read_bytes()
    with pytest.raises(ValueError, match="env.task: checkpoint 'PickCube-v1' vs requested 'PushCube-v1'"):
        train(tiny_config(run, task="PushCube-v1", resume=True, total_steps=300))
    with pytest.raises(FileExistsError, match="pass --resume=true"):
        train(tiny_config(run))
    assert (run / "checkpoints" / "last" / sac.MODEL_FILE).read_bytes() == before  # nothing overwritten


def test_failed_checkpoint_write_keeps_previous(trained_run: Path, tmp_path: Path, monkeypatch):
    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    last = run / "checkpoints" / "last"
    before = (last / sac.MODEL_FILE).read_bytes()
    expert = SACExpert.load(run)

    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(sac.checkpoint, "save_file", boom)
    with pytest.raises(OSError, match="disk full"):
        sac.save_checkpoint(last, expert.agent, expert.env_info, {"env_steps": 1}, None, None)
    assert (last / sac.MODEL_FILE).read_bytes() == before
    assert sorted(p.name for p in last.parent.iterdir()) == sorted(
        p.name for p in (trained_run / "checkpoints").iterdir())  # no temp folder left


def test_cli_reports_bad_input_as_one_line(tmp_path: Path, capsys):
    from lerobot_flowmpc.experts.sac.cli import main

    with pytest.raises(SystemExit, match="^error: --resume given but") as err:
        main([f"--output_dir={tmp_path / 'x'}", "--resume=true"])
    with pytest.raises(SystemExit, match="^error: gamma must be in") as err:
        main(["--gamma=1.5"])
    with pytest.raises(SystemExit, match="^error: sim_backend must be 'cpu' or 'gpu', got 'tpu'$") as err:
        main(["--env.sim_backend=tpu"])
    with pytest.raises(SystemExit, match=r"^error: `num_q`: Couldn't parse 'two' into an int \(invalid "
                       r"literal for int\(\) with base 10: 'two'\)$") as err:
        main(["--num_q=two"])
    assert "\n" not in str(err.value.code) and err.value.code != 0  # one line, non-zero exit status


def test_cli_help_lists_every_option_with_its_default(capsys):
    from lerobot_flowmpc.experts.sac.cli import main

    with pytest.raises(SystemExit) as err:
        main(["--help"])
    assert err.value.code == 0
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    assert "--config_path" in text
    assert ("--env.task str ManiSkill task id (registered by `mani_skill.envs`). "
            "(default: PickCube-v1)") in text
    assert "--env.reward_mode str" in text and "(default: normalized_dense)" in text
    assert "--gamma float Discount factor" in text and "(default: 0.8)" in text
    for name in ("n_envs", "output_dir", "resume", "hidden_dims", "eval.n_episodes", "eval_freq", "seed"):
        assert f"--{name} " in text


def test_cli_config_path_gives_the_same_config_as_flags(tmp_path: Path):
    from lerobot_flowmpc.cli_config import parse_cli

    flags = ["--env.task=PickSingleYCB-v1", "--env.control_mode=pd_ee_delta_pose", "--hidden_dims=[64,32]",
             "--obs_norm=false", "--utd_ratio=2", "--resume=true", f"--output_dir={tmp_path}"]
    from_flags = parse_cli(SACConfig, flags)
    assert from_flags.env == SACEnvConfig(task="PickSingleYCB-v1", control_mode="pd_ee_delta_pose")
    assert from_flags.hidden_dims == (64, 32) and from_flags.obs_norm is False and from_flags.utd_ratio == 2.0
    path = tmp_path / "sac.json"
    path.write_text(json.dumps({"env": {"task": "PickSingleYCB-v1", "control_mode": "pd_ee_delta_pose"},
                                "hidden_dims": [64, 32], "obs_norm": False, "utd_ratio": 2, "resume": True,
                                "output_dir": str(tmp_path)}))
    assert parse_cli(SACConfig, [f"--config_path={path}"]) == from_flags
    # flags beside the file override it
    assert parse_cli(SACConfig, [f"--config_path={path}", "--utd_ratio=0.5"]).utd_ratio == 0.5


def test_config_json_reads_checkpoints_with_flat_env_keys():
    from lerobot_flowmpc.experts.sac.config import config_from_json, config_to_json

    cfg = config_from_json({"env_id": "PushCube-v1", "control_mode": "pd_ee_delta_pose", "sim_backend": "cpu",
                            "reward_mode": "dense", "gamma": 0.5, "hidden_dims": [8], "no_longer_a_field": 1})
    assert cfg.env == SACEnvConfig("PushCube-v1", "pd_ee_delta_pose", "dense", "cpu")
    assert (cfg.gamma, cfg.hidden_dims) == (0.5, (8,))
    assert config_from_json(config_to_json(cfg)) == cfg
    assert config_to_json(cfg)["env"]["task"] == "PushCube-v1"


def test_config_json_reads_checkpoints_with_the_earlier_evaluation_and_checkpoint_names():
    from lerobot_flowmpc.experts.sac.config import config_from_json, config_to_json

    cfg = config_from_json({"eval_every": 700, "eval_episodes": 3, "eval_seed": 5, "checkpoint_every": 900,
                            "num_envs": 4, "utd": 0.25})
    assert (cfg.eval_freq, cfg.eval, cfg.save_freq) == (700, SACEvalConfig(n_episodes=3, seed=5), 900)
    assert (cfg.n_envs, cfg.utd_ratio) == (4, 0.25)
    assert config_from_json(config_to_json(cfg)) == cfg
    assert config_to_json(cfg)["eval"] == {"n_episodes": 3, "batch_size": 2, "seed": 5}


def test_wilson_interval_known_values():
    from lerobot_flowmpc.eval.metrics import wilson_interval  # the one the benchmarks print

    lo, hi = wilson_interval(50, 100)
    assert (round(lo, 4), round(hi, 4)) == (0.4038, 0.5962)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and round(hi, 4) == 0.2775
    lo, hi = wilson_interval(10, 10)
    assert round(lo, 4) == 0.7225 and math.isclose(hi, 1.0)
