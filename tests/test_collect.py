"""Scripted-expert collection into a LeRobotDataset: layout, columns, episode boundaries, and values equal to
what the env produced (the dataset's actions are replayed in a fresh env from the same seeds; CPU physics is
deterministic, so every observation must match exactly)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_flowmpc.datasets import check_env_matches, read_env_metadata
from lerobot_flowmpc.datasets.collect import collect_demos, make_expert
from lerobot_flowmpc.datasets.env_metadata import ENV_META_FILE
from lerobot_flowmpc.envs.configuration_maniskill import ManiSkillEnvConfig
from lerobot_flowmpc.envs.maniskill import ManiSkillLeRobotEnv

CAM = 32


def _rows(ds: LeRobotDataset, key: str) -> np.ndarray:
    return np.stack([np.asarray(v) for v in ds.hf_dataset[key]])


def _replay(cfg: ManiSkillEnvConfig, ds: LeRobotDataset, seed: int) -> None:
    """Replay each episode's actions from reset(seed + e) ; compare each frame to the env's output."""
    env = ManiSkillLeRobotEnv(
        dataclasses.replace(cfg, privileged_state=True, render=False, sim_backend="cpu")
    )
    ep_index = _rows(ds, "episode_index")
    try:
        for e in range(ds.meta.total_episodes):
            rows = np.flatnonzero(ep_index == e)
            obs, _ = env.reset(seed=seed + e)
            for i in rows:
                item = ds[int(i)]
                np.testing.assert_array_equal(item["observation.state"].numpy(), obs["agent_pos"])
                if cfg.privileged_state:
                    np.testing.assert_array_equal(
                        item["observation.environment_state"].numpy(), obs["environment_state"]
                    )
                for cam in cfg.cameras:
                    img = item[
                        f"observation.images.{cam}"
                    ]  # (3, H, W) float in [0, 1], PNG storage: lossless
                    got = torch.round(img * 255).to(torch.uint8).permute(1, 2, 0).numpy()
                    np.testing.assert_array_equal(got, obs["pixels"][cam])
                obs, reward, _, truncated, info = env.step(item["action"].numpy())
                assert item["next.reward"].item() == np.float32(reward)
                assert item["next.success"].item() == info["is_success"]
                assert item["next.done"].item() == truncated
    finally:
        env.close()


def _check_layout(ds: LeRobotDataset, cfg: ManiSkillEnvConfig, n_eps: int) -> None:
    T = cfg.episode_length
    assert ds.meta.total_episodes == n_eps and ds.meta.total_frames == n_eps * T and len(ds) == n_eps * T
    assert ds.fps == cfg.fps == 20
    np.testing.assert_array_equal(_rows(ds, "episode_index"), np.repeat(np.arange(n_eps), T))
    np.testing.assert_array_equal(_rows(ds, "frame_index"), np.tile(np.arange(T), n_eps))
    np.testing.assert_array_equal(_rows(ds, "index"), np.arange(n_eps * T))
    done = _rows(ds, "next.done").reshape(n_eps, T)
    assert done[:, -1].all() and not done[:, :-1].any()  # every episode ends exactly at its last frame
    success = _rows(ds, "next.success")
    reward = _rows(ds, "next.reward")
    assert reward.dtype == np.float32 and success.dtype == np.bool_ and done.dtype == np.bool_
    np.testing.assert_array_equal(reward, success.astype(np.float32))  # binary reward = ManiSkill sparse
    item = ds[0]
    assert (
        item["observation.state"].shape == (cfg.agent_pos_dim,)
        and item["observation.state"].dtype == torch.float32
    )
    assert item["action"].shape == (cfg.action_dim,) and item["action"].dtype == torch.float32
    assert item["task"] == cfg.task_description
    for cam in cfg.cameras:
        assert item[f"observation.images.{cam}"].shape == (3, cfg.camera_height, cfg.camera_width)
    assert ("observation.environment_state" in ds.features) == cfg.privileged_state


def test_collect_state_scripted(tmp_path):
    cfg = ManiSkillEnvConfig(obs_mode="state", episode_length=30, sim_backend="cpu", render=False)
    res = collect_demos(cfg, tmp_path / "ds", 3, seed=7, progress=False)
    assert (res.num_episodes, res.num_frames, res.attempts) == (3, 90, 3)
    ds = LeRobotDataset("local/state", root=res.root)
    _check_layout(ds, cfg, 3)
    assert _rows(ds, "next.success").any()  # the scripted expert succeeds within 30 steps
    assert ds.features["observation.state"]["shape"] == (42,)
    _replay(cfg, ds, seed=7)
    meta = read_env_metadata(ds.meta)
    assert meta["env_id"] == "PickCube-v1" and meta["obs_mode"] == "state" and meta["camera_size"] is None
    check_env_matches(ds.meta, cfg)
    with pytest.raises(ValueError, match=r"obs_mode: dataset 'state' vs env 'rgb'"):
        check_env_matches(ds.meta, dataclasses.replace(cfg, obs_mode="rgb"))
    with pytest.raises(ValueError, match="control_mode.*reward_mode"):
        check_env_matches(
            ds.meta, dataclasses.replace(cfg, control_mode="pd_ee_delta_pose", reward_mode="dense")
        )
    with pytest.raises(ValueError, match="privileged_state"):
        check_env_matches(ds.meta, dataclasses.replace(cfg, privileged_state=True))
    with pytest.raises(ValueError, match=r"fps: dataset 20 vs env 10 \(--env.fps\)"):
        check_env_matches(ds.meta, dataclasses.replace(cfg, fps=10))


def test_collect_rgb_images_exact(tmp_path):
    cfg = ManiSkillEnvConfig(
        obs_mode="rgb",
        episode_length=6,
        camera_width=CAM,
        camera_height=CAM,
        privileged_state=True,
        sim_backend="cpu",
        render=False,
    )
    res = collect_demos(cfg, tmp_path / "ds", 3, seed=3, use_videos=False, progress=False)
    ds = LeRobotDataset("local/rgb", root=res.root)
    _check_layout(ds, cfg, 3)
    assert ds.meta.image_keys == ["observation.images.base_camera"] and not ds.meta.video_keys
    assert ds.features["observation.state"]["shape"] == (29,)
    _replay(cfg, ds, seed=3)
    meta = read_env_metadata(ds)
    assert meta["camera_size"] == [CAM, CAM] and meta["privileged_state"] is True
    check_env_matches(ds, cfg)
    check_env_matches(ds, dataclasses.replace(cfg, privileged_state=False))  # extra privileged data is fine
    with pytest.raises(ValueError, match="camera_size"):
        check_env_matches(ds, dataclasses.replace(cfg, camera_width=64))


def test_collect_video_default(tmp_path):
    cfg = ManiSkillEnvConfig(
        obs_mode="rgb", episode_length=4, camera_width=CAM, camera_height=CAM, sim_backend="cpu", render=False
    )
    res = collect_demos(cfg, tmp_path / "ds", 1, progress=False)
    ds = LeRobotDataset("local/rgb_video", root=res.root)
    assert ds.meta.video_keys == ["observation.images.base_camera"]
    frames = torch.stack([ds[i]["observation.images.base_camera"] for i in range(len(ds))])
    assert frames.shape == (4, 3, CAM, CAM)
    # The robot moves, so decoded frames must differ (exact pixels are checked with image storage).
    assert (frames[0] - frames[-1]).abs().mean() > 0


def test_collect_errors_leave_nothing(tmp_path):
    cfg = ManiSkillEnvConfig(obs_mode="state", episode_length=5, sim_backend="cpu", render=False)
    # 5 steps are too few for the scripted expert to succeed: filtering runs out of attempts
    with pytest.raises(RuntimeError, match=r"Only 0/2 successful episodes in 2 attempts"):
        collect_demos(cfg, tmp_path / "ds", 2, keep_only_successful=True, max_attempts=2, progress=False)
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "ds").mkdir()
    (tmp_path / "ds" / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="already exists"):
        collect_demos(cfg, tmp_path / "ds", 1, progress=False)
    assert [p.name for p in (tmp_path / "ds").iterdir()] == ["keep.txt"]
    with pytest.raises(ValueError, match="needs --expert_path"):
        make_expert("sac", cfg)
    with pytest.raises(ValueError, match="Unknown expert"):
        make_expert("human", cfg)
    with pytest.raises(ValueError, match="has no " + ENV_META_FILE):
        check_env_matches(tmp_path / "ds", cfg)


def test_collect_with_sac_checkpoint_cli(tmp_path, capsys):
    """A short SAC run's checkpoint drives flowmpc-collect (--expert=sac), checked against the env."""
    from lerobot_flowmpc.datasets.cli import collect_main
    from lerobot_flowmpc.experts.sac import SACConfig, SACEnvConfig, SACEvalConfig, SACExpert, train

    run = tmp_path / "sac"
    train(
        SACConfig(
            env=SACEnvConfig(task="PickCube-v1", control_mode="pd_ee_delta_pos"),
            n_envs=2,
            total_steps=40,
            learning_starts=20,
            batch_size=16,
            hidden_dims=(32, 32),
            utd_ratio=0.5,
            buffer_size=1000,
            eval_freq=0,
            eval=SACEvalConfig(n_episodes=1),
            save_freq=40,
            output_dir=str(run),
            progress=False,
            device="cpu",
            seed=0,
        )
    )
    root = tmp_path / "ds"
    args = [
        "--expert=sac",
        f"--expert_path={run}",
        "--env.obs_mode=state",
        "--n_episodes=2",
        "--env.episode_length=5",
        "--env.privileged_state=true",
        f"--dataset.root={root}",
    ]
    assert collect_main(args) == 0
    assert "wrote 2 episodes / 10 frames" in capsys.readouterr().out
    ds = LeRobotDataset("local/sac", root=root)
    expert = SACExpert.load(run)
    states = _rows(ds, "observation.environment_state")  # (10, 42)
    # the stored actions are the expert's (queried one state at a time, as during collection)
    np.testing.assert_array_equal(_rows(ds, "action"), np.concatenate([expert.act(s[None]) for s in states]))
    assert read_env_metadata(ds)["expert"] == "sac"
    # a checkpoint trained with another control mode is refused before anything is written
    with pytest.raises(SystemExit, match="control_mode=pd_ee_delta_pos"):
        collect_main(args[:-1] + [f"--dataset.root={tmp_path / 'ds2'}",
                                  "--env.control_mode=pd_ee_delta_pose"])
    assert not (tmp_path / "ds2").exists()


def test_collect_with_action_noise_records_the_executed_actions(tmp_path):
    cfg = ManiSkillEnvConfig(obs_mode="state", episode_length=12, sim_backend="cpu", render=False)
    clean = collect_demos(cfg, tmp_path / "clean", 2, seed=3, progress=False)
    noisy = collect_demos(cfg, tmp_path / "noisy", 2, seed=3, progress=False, action_noise_std=0.2)
    ds_clean = LeRobotDataset("local/clean", root=clean.root)
    ds_noisy = LeRobotDataset("local/noisy", root=noisy.root)
    a_clean, a_noisy = _rows(ds_clean, "action"), _rows(ds_noisy, "action")
    assert np.abs(a_noisy).max() <= 1.0 and not np.allclose(a_clean, a_noisy)
    assert 0.05 < np.std(a_noisy[:, :3] - a_clean[:, :3]) < 1.0  # noise at about its std (first steps align)
    _replay(cfg, ds_noisy, seed=3)  # the recorded (noisy) actions reproduce every observation exactly
    assert read_env_metadata(ds_noisy.meta)["action_noise_std"] == 0.2
    again = collect_demos(cfg, tmp_path / "again", 2, seed=3, progress=False, action_noise_std=0.2)
    np.testing.assert_array_equal(_rows(LeRobotDataset("local/again", root=again.root), "action"), a_noisy)
    with pytest.raises(ValueError, match="action_noise_std"):
        collect_demos(cfg, tmp_path / "bad", 1, progress=False, action_noise_std=-0.1)
    assert not (tmp_path / "bad").exists()


def test_collect_cli_help_lists_every_option_with_its_default(capsys):
    from lerobot_flowmpc.datasets.cli import collect_main

    with pytest.raises(SystemExit) as err:
        collect_main(["--help"])
    assert err.value.code == 0
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    assert "--config_path" in text
    assert "--n_episodes int Number of episodes to write. (default: 10)" in text
    assert "--env.task [str] ManiSkill task id" in text and "(default: PickCube-v1)" in text
    assert "--dataset.root [str] Folder the dataset is written to" in text
    assert "--dataset.writer.vcodec str Video codec" in text and "(default: h264)" in text
    for name in ("seed", "expert", "expert_path", "only_successful", "success_criterion", "max_attempts",
                 "action_noise_std", "env.obs_mode", "env.control_mode", "env.reward_mode",
                 "env.privileged_state", "env.camera_width", "env.episode_length", "dataset.repo_id",
                 "dataset.video", "dataset.push_to_hub", "dataset.private", "dataset.writer.crf",
                 "dataset.writer.streaming"):
        assert f"--{name} " in text, name


def test_collect_cli_config_path_gives_the_same_config_as_flags(tmp_path):
    import json

    from lerobot_flowmpc.cli_config import parse_cli
    from lerobot_flowmpc.datasets.cli import CollectConfig

    flags = ["--env.obs_mode=state", "--env.privileged_state=true", "--n_episodes=3",
             "--only_successful=true", "--dataset.root=out", "--dataset.video=false",
             "--dataset.writer.preset=8", "--seed=5"]
    from_flags = parse_cli(CollectConfig, flags)
    assert from_flags.env.obs_mode == "state" and from_flags.env.privileged_state
    assert (from_flags.dataset.writer.preset == 8 and not from_flags.dataset.video
            and from_flags.only_successful)
    config = {"env": {"obs_mode": "state", "privileged_state": True}, "n_episodes": 3,
              "only_successful": True, "dataset": {"root": "out", "video": False, "writer": {"preset": 8}},
              "seed": 5}
    (tmp_path / "collect.json").write_text(json.dumps(config))
    assert parse_cli(CollectConfig, [f"--config_path={tmp_path / 'collect.json'}"]) == from_flags
    (tmp_path / "collect.yaml").write_text(
        "env: {obs_mode: state, privileged_state: true}\nn_episodes: 3\nonly_successful: true\n"
        "dataset: {root: out, video: false, writer: {preset: 8}}\nseed: 5\n"
    )
    assert parse_cli(CollectConfig, [f"--config_path={tmp_path / 'collect.yaml'}"]) == from_flags
    # flags beside the file override it
    assert parse_cli(CollectConfig, [f"--config_path={tmp_path / 'collect.json'}", "--seed=9"]).seed == 9


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--n_episodes=0"], "--n_episodes must be >= 1, got 0"),
        (["--env.task=Bogus-v1"], "Unknown ManiSkill task 'Bogus-v1'"),
        (["--env.obs_mode=depth"], "Unsupported obs_mode 'depth'"),
        (["--dataset.writer.gop=0"], "gop=0 must be >= 1"),
        (["--n_episodes=ten"], "`n_episodes`: Couldn't parse 'ten' into an int"),
        (["--expert=human"], "--expert must be one of ['scripted', 'sac'], got 'human'"),
    ],
)
def test_collect_cli_bad_value_is_one_line(tmp_path, capsys, args, message):
    from lerobot_flowmpc.datasets.cli import collect_main

    capsys.readouterr()
    with pytest.raises(SystemExit) as err:
        collect_main([f"--dataset.root={tmp_path / 'ds'}", *args])
    code = err.value.code
    # the env config's own checks print their line while draccus parses (compat.reports_errors), then exit 1
    text = code if isinstance(code, str) else capsys.readouterr().err.rstrip("\n")
    assert code == 1 or isinstance(code, str)
    assert text.startswith("error: ") and message in text and "\n" not in text
    assert not (tmp_path / "ds").exists()
    with pytest.raises(SystemExit, match="^error: --dataset.root is required"):
        collect_main([])


WRAPPERS = {"flowmpc-collect": "collect_demos.py", "flowmpc-convert": "convert_maniskill.py",
            "flowmpc-train-sac": "train_sac_expert.py"}


def test_dataset_commands_are_console_scripts_with_thin_wrappers():
    import importlib
    import tomllib
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    scripts = tomllib.loads((repo / "pyproject.toml").read_text())["project"]["scripts"]
    for name, wrapper in WRAPPERS.items():
        module, func = scripts[name].split(":")
        assert callable(getattr(importlib.import_module(module), func)), name
        text = (repo / "datasets_scripts" / wrapper).read_text()
        assert f"from {module} import {func}" in text and len(text.splitlines()) <= 10, wrapper


@pytest.mark.slow
@pytest.mark.parametrize("wrapper", sorted(WRAPPERS.values()))
def test_wrapper_help_runs(wrapper):
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, str(repo / "datasets_scripts" / wrapper), "--help"], cwd=repo,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "--config_path" in proc.stdout and "(default: " in proc.stdout and "--env." in proc.stdout
