"""Online training: replay == LeRobotDataset sampling, a real short run, kill + resume, lerobot-eval load."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from lerobot_flowmpc.envs.configuration_maniskill import ManiSkillEnvConfig
from lerobot_flowmpc.online.replay import ReplayBuffer, replay_from_dataset

EPISODE_LENGTH = 8
ENV_ARGS = ["--env.type=maniskill", "--env.obs_mode=state", f"--env.episode_length={EPISODE_LENGTH}",
            "--env.sim_backend=cpu", "--env.render=false"]
TINY_FLOWMPC = [
    "--policy.type=flowmpc", "--policy.hidden_dim=32", "--policy.num_q=2", "--policy.num_samples=16",
    "--policy.num_fm_samples=4", "--policy.iterations=1", "--policy.num_elites=4", "--policy.device=cpu",
    "--policy.push_to_hub=false",
]
SUBPROCESS_ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def env_config(**kw) -> ManiSkillEnvConfig:
    return ManiSkillEnvConfig(obs_mode="state", episode_length=EPISODE_LENGTH, sim_backend="cpu", **kw)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory, tiny_dataset, fm_checkpoint):
    """Random-action episodes of the real env and an untrained FM on their statistics; runs go to root."""
    ds = tiny_dataset(env=env_config(), n_episodes=2, episode_len=EPISODE_LENGTH, repo_id="local/online_tiny")
    return {"root": tmp_path_factory.mktemp("online"), "ds": ds, "fm": fm_checkpoint(dataset=ds)}


def test_replay_samples_like_lerobot_dataset(tiny):
    """Same frames, same pad masks as LeRobotDataset(delta_timestamps) for every index."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    src = tiny["ds"]
    keys = ["observation.state", "action", "next.reward", "next.done", "next.success"]
    obs_d, act_d, rew_d = [-1, 0, 1], [0, 1], [0, 1]
    fps = src.meta.fps
    ds = LeRobotDataset(src.repo_id, root=src.root, delta_timestamps={
        "observation.state": [d / fps for d in obs_d], "action": [d / fps for d in act_d],
        "next.reward": [d / fps for d in rew_d]})
    replay = replay_from_dataset(src, keys)
    assert len(replay) == len(ds) == 2 * EPISODE_LENGTH and replay.n_expert_frames == len(ds)
    idx = np.arange(len(ds))
    got = replay.gather(idx, obs_d, act_d, rew_d)
    for i in idx:
        item = ds[int(i)]
        for key in ("observation.state", "action"):
            assert torch.equal(got[key][i], item[key])
            assert torch.equal(got[f"{key}_is_pad"][i], item[f"{key}_is_pad"])
        assert torch.equal(got["next.reward"][i], item["next.reward"].reshape(-1))
        assert torch.equal(got["next.reward_is_pad"][i], item["next.reward_is_pad"])
        assert bool(got["next.done"][i]) == bool(item["next.done"])
    # expert/online mixing: exactly round(fraction * B) samples from the expert frames
    online = {k: replay.column(k)[:EPISODE_LENGTH] for k in keys}
    replay.add_episode(online)
    ix = replay._sample_indices(64, torch.Generator().manual_seed(0), expert_fraction=0.25)
    assert (ix < replay.n_expert_frames).sum() == 16 and (ix >= replay.n_expert_frames).sum() == 48
    with pytest.raises(ValueError, match="before online"):
        replay.add_episode(online, expert=True)
    # save/load round trip is exact
    replay.save(tiny["root"] / "rb")
    back = ReplayBuffer.load(tiny["root"] / "rb")
    assert back.episode_bounds == replay.episode_bounds and back.n_expert_frames == replay.n_expert_frames
    for k in keys:
        assert np.array_equal(back.column(k), replay.column(k))


def _train_cmd(tiny, out, *extra):
    return [sys.executable, "-m", "lerobot_flowmpc.online.train_online",
            f"--dataset.repo_id={tiny['ds'].repo_id}", f"--dataset.root={tiny['ds'].root}",
            *TINY_FLOWMPC, f"--policy.fm_policy_path={tiny['fm']}", *ENV_ARGS,
            "--batch_size=8", f"--save_freq={EPISODE_LENGTH}", "--eval_freq=-1", f"--output_dir={out}",
            *extra]


def _online_state(ckpt: Path) -> dict:
    return json.loads((ckpt / "training_state" / "online_state.json").read_text())


def _replay_meta(ckpt: Path) -> dict:
    return json.loads((ckpt / "training_state" / "replay.json").read_text())


@pytest.mark.slow
def test_online_kill_resume_and_lerobot_eval(tiny, monkeypatch):
    out = tiny["root"] / "run"
    last = out / "checkpoints" / "last"
    # 1) A long run, killed (SIGKILL) as soon as its first checkpoint exists.
    proc = subprocess.Popen(_train_cmd(tiny, out, "--online_steps=100000"), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=SUBPROCESS_ENV, start_new_session=True)
    deadline = time.time() + 150
    while not last.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)
    first_out = proc.communicate()[0]
    assert last.exists(), first_out[-3000:]
    state = _online_state(last)
    meta = _replay_meta(last)
    killed_at = last.resolve()
    n_expert = 2 * EPISODE_LENGTH
    assert state["env_steps"] >= EPISODE_LENGTH and state["env_steps"] % EPISODE_LENGTH == 0
    # the replay holds the expert transitions plus exactly the collected ones
    assert meta["n_expert_frames"] == n_expert and meta["n_frames"] == n_expert + state["env_steps"]
    assert state["updates"] == state["env_steps"]  # utd_ratio 1
    rows = [line for line in first_out.splitlines() if "| loss " in line]
    losses = [float(line.split("| loss ")[1].split()[0]) for line in rows]
    assert losses and all(np.isfinite(losses))

    # 2) Resume for one more episode: counters and replay continue from the checkpoint.
    target = state["env_steps"] + EPISODE_LENGTH
    cmd = _train_cmd(tiny, out, "--resume=true", f"--online_steps={target}", "--save_rollouts=true",
                     f"--eval_freq={EPISODE_LENGTH}", "--eval.n_episodes=2", "--eval.batch_size=2",
                     "--eval.seed=7")
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=200, env=SUBPROCESS_ENV)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    assert (f"Resumed from {killed_at}: {state['env_steps']} env steps" in res.stdout)
    assert f"replay {meta['n_frames']} frames ({n_expert} expert + {state['env_steps']} online)" in res.stdout
    new_last = out / "checkpoints" / "last"
    assert new_last.resolve().name == f"{target:06d}"
    assert _online_state(new_last)["env_steps"] == target
    assert _online_state(new_last)["updates"] == state["updates"] + EPISODE_LENGTH
    assert _replay_meta(new_last)["n_frames"] == meta["n_frames"] + EPISODE_LENGTH
    # the success curve: FM alone once, then the planner at the resumed step count and after each eval_freq
    curve = json.loads((out / "curve.json").read_text())
    assert [pt["env_steps"] for pt in curve["points"]] == [state["env_steps"], target]
    assert curve["meta"]["seeds"] == [7, 8] and curve["meta"]["n_episodes"] == 2
    assert curve["fm"]["end"] == 0.0 and curve["fm"]["anytime"] == 0.0  # an untrained FM, 8-step episodes
    assert (out / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert f"eval @ env_steps {target}" in res.stdout
    # online rollouts written as a LeRobotDataset
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rollouts = LeRobotDataset(f"{tiny['ds'].repo_id}_online", root=out / "online_rollouts")
    assert rollouts.num_frames == target and rollouts.num_episodes == target // EPISODE_LENGTH

    # 3) The checkpoint loads and runs in lerobot-eval (its entry point, in-process to save a start-up).
    from lerobot.scripts import lerobot_eval

    argv = ["lerobot-eval", f"--policy.path={new_last / 'pretrained_model'}", *ENV_ARGS,
            "--eval.n_episodes=1", "--eval.batch_size=1", f"--output_dir={tiny['root'] / 'le_eval'}"]
    monkeypatch.setattr(sys, "argv", argv)
    lerobot_eval.eval_main()
    monkeypatch.undo()
    info = json.loads((tiny["root"] / "le_eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1

    # 4) flowmpc-eval compares the planner modes of this one checkpoint on the same seeds.
    from lerobot_flowmpc.eval import cli

    modes = cli.main([*ENV_ARGS, f"--policy.path={new_last / 'pretrained_model'}", "--label=online",
                           "--modes=flowmpc,mppi,fm_only", "--n_episodes=1", "--seed=3",
                           f"--output_dir={tiny['root'] / 'modes'}"])
    assert list(modes["results"]) == ["online:flowmpc", "online:mppi", "online:fm_only"]
    assert [r["overrides"] for r in modes["results"].values()] == [["--mode=flowmpc"], ["--mode=mppi"],
                                                                    ["--mode=fm_only"]]
    assert all(r["seeds"] == [3] for r in modes["results"].values())
    md = (tiny["root"] / "modes" / "results.md").read_text()
    assert md.startswith("Env seeds 3-3 (up to 1 episodes per policy")
    assert "| online:fm_only | 1 | end | 0 | 0 | 0 | 0 | 1 |" in md  # paired against the first variant


def test_bad_inputs(tiny, tmp_path):
    import draccus

    from lerobot_flowmpc.online.config import OnlineTrainConfig
    from lerobot_flowmpc.online.train_online import train_online

    cmd = _train_cmd(tiny, tmp_path / "none", "--resume=true")[3:]
    args = [a for a in cmd if not a.startswith("--policy.")]
    cfg = draccus.parse(OnlineTrainConfig, args=args)
    with pytest.raises(SystemExit, match="does not exist: start without --resume"):
        train_online(cfg)
    with pytest.raises(draccus.utils.ParsingError) as err:  # draccus wraps the config's ValueError
        draccus.parse(OnlineTrainConfig, args=[*args, "--expert_fraction=1.5"])
    assert "expert_fraction must be in [0, 1] or null, got 1.5" in str(err.value.__cause__)
    assert not (tmp_path / "none").exists()  # nothing written on bad input


def test_env_must_match_the_recorded_dataset(tiny, tmp_path):
    import shutil

    import draccus

    from lerobot_flowmpc.datasets.env_metadata import env_metadata, write_env_metadata
    from lerobot_flowmpc.online.config import OnlineTrainConfig
    from lerobot_flowmpc.online.train_online import train_online

    root = tmp_path / "ds"
    shutil.copytree(tiny["ds"].root, root)
    write_env_metadata(root, env_metadata(env_config(), source="collect"))  # recorded with sparse reward
    args = [f"--dataset.root={root}" if a.startswith("--dataset.root") else a
            for a in _train_cmd(tiny, tmp_path / "run")[3:]]
    cfg = draccus.parse(OnlineTrainConfig, args=[*args, "--env.reward_mode=dense"])
    with pytest.raises(SystemExit, match="reward_mode: dataset 'sparse' vs env 'dense'"):
        train_online(cfg)
    assert not (tmp_path / "run").exists()  # stopped before anything was written


def test_online_evaluation_leaves_the_run_random_states_as_they_were(monkeypatch):
    # An evaluation that draws from every source the collection uses must leave them exactly as it found
    # them, so a run with periodic evaluations collects the same transitions as one without.
    import random

    import numpy as np
    import torch

    from lerobot_flowmpc.eval.metrics import EpisodeResult
    from lerobot_flowmpc.online import evaluation

    class Policy:
        explore = True
        generator = torch.Generator().manual_seed(3)

        class config:  # noqa: N801 - a stand-in for the policy config
            mode = "flowmpc"

        def eval(self):
            return self

    def fake_evaluate(policy, *args):
        assert policy.explore is False and policy.config.mode == "fm_only"
        torch.rand(5), np.random.rand(5), random.random(), torch.rand(5, generator=policy.generator)
        return [EpisodeResult(seed=0, anytime=True, end=False, sum_reward=1.0, length=3)]

    monkeypatch.setattr(evaluation, "evaluate_policy", fake_evaluate)
    policy = Policy()
    torch.manual_seed(0), np.random.seed(0), random.seed(0)
    expected = torch.rand(3), np.random.rand(3), random.random(), torch.rand(3, generator=policy.generator)
    torch.manual_seed(0), np.random.seed(0), random.seed(0)
    policy.generator.manual_seed(3)
    out = evaluation.evaluate_planner(policy, None, None, None, None, None, 1, 0, mode="fm_only")
    got = torch.rand(3), np.random.rand(3), random.random(), torch.rand(3, generator=policy.generator)
    assert torch.equal(got[0], expected[0]) and np.array_equal(got[1], expected[1])
    assert got[2] == expected[2] and torch.equal(got[3], expected[3])
    assert (policy.explore, policy.config.mode) == (True, "flowmpc")
    assert (out["eval_end_success"], out["eval_anytime_success"], out["eval_episodes"]) == (0.0, 1.0, 1)


@pytest.mark.slow
def test_a_resumed_run_continues_bit_for_bit(tiny):
    # Two rounds of collection and updates in one go, against one round, then a resume for the second: the
    # weights and the replay must be identical (every generator the run draws from is checkpointed).
    from safetensors.torch import load_file

    def run(out, steps, *extra):
        res = subprocess.run(_train_cmd(tiny, out, f"--online_steps={steps}", "--action_noise_std=0.1",
                                        *extra),
                             capture_output=True, text=True, env=SUBPROCESS_ENV, timeout=300)
        assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]

    full, part = tiny["root"] / "bit_full", tiny["root"] / "bit_part"
    run(full, 2 * EPISODE_LENGTH)
    run(part, EPISODE_LENGTH)
    run(part, 2 * EPISODE_LENGTH, "--resume=true")
    a, b = (d / "checkpoints" / "last" for d in (full, part))
    assert _online_state(a) == _online_state(b)
    wa, wb = (load_file(str(c / "pretrained_model" / "model.safetensors")) for c in (a, b))
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    ra, rb = (ReplayBuffer.load(c / "training_state") for c in (a, b))
    assert ra.episode_bounds == rb.episode_bounds
    for k in ("observation.state", "action", "next.reward"):
        assert np.array_equal(ra.column(k), rb.column(k))
