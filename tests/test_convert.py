"""ManiSkill .h5/.json -> LeRobotDataset conversion, checked element by element against the .h5.

Trajectories are recorded inside the tests with ManiSkill's own `RecordEpisode` (tiny 32x32 camera, short
episodes) in three file layouts: obs_mode "state" (flat vector), "rgb+state" (flat state + camera) and "rgb"
(agent/extra dicts + camera, recorded with dense reward so the binary reward must be derived).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pandas as pd
import pytest
import torch
from conftest import assert_nothing_left

from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_flowmpc.datasets import check_env_matches, read_env_metadata
from lerobot_flowmpc.datasets import convert as convert_mod
from lerobot_flowmpc.datasets.convert import ConversionError, convert_maniskill
from lerobot_flowmpc.datasets.writer_options import WriterOptions
from lerobot_flowmpc.envs.configuration_maniskill import PROPRIO_KEYS, ManiSkillEnvConfig
from lerobot_flowmpc.envs.maniskill import state_layout
from lerobot_flowmpc.experts.scripted import ScriptedPickExpert

CAM = 32
TASK = "PickCube-v1"


def _record(
    out_dir: Path, name: str, obs_mode: str, reward_mode: str, episodes: int, steps: int, scripted: bool
) -> Path:
    import mani_skill.envs  # noqa: F401
    from mani_skill.utils.wrappers.record import RecordEpisode

    env = gym.make(
        TASK,
        obs_mode=obs_mode,
        control_mode="pd_ee_delta_pos",
        reward_mode=reward_mode,
        sensor_configs=dict(width=CAM, height=CAM),
        sim_backend="physx_cpu",
        render_backend="cpu",
        max_episode_steps=steps,
    )
    env = RecordEpisode(env, output_dir=str(out_dir), trajectory_name=name, save_video=False)
    expert = ScriptedPickExpert(TASK)
    rng = np.random.default_rng(0)
    for ep in range(episodes):
        obs, _ = env.reset(seed=100 + ep)
        expert.reset()
        for _ in range(steps):
            if scripted:
                state = obs["state"] if isinstance(obs, dict) else obs  # (1, 42)
                action = torch.from_numpy(expert.act(state.numpy()))
            else:
                action = torch.from_numpy(rng.uniform(-1, 1, (1, 4)).astype(np.float32))
            obs, _, terminated, truncated, _ = env.step(action)
            if bool(terminated[0]) or bool(truncated[0]):
                break
    env.close()
    return out_dir / f"{name}.h5"


@pytest.fixture(scope="module")
def traj_files(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("traj")
    return {
        "state": _record(d, "state", "state", "sparse", episodes=3, steps=30, scripted=True),
        "rgb_state": _record(d, "rgb_state", "rgb+state", "sparse", episodes=2, steps=8, scripted=True),
        "rgb": _record(d, "rgb", "rgb", "normalized_dense", episodes=2, steps=5, scripted=False),
    }


def _frames_by_episode(ds: LeRobotDataset) -> dict[int, list[int]]:
    ep = np.asarray(ds.hf_dataset["episode_index"])
    return {int(e): np.flatnonzero(ep == e).tolist() for e in np.unique(ep)}


def _col(ds: LeRobotDataset, key: str, rows: list[int]) -> np.ndarray:
    return np.stack([np.asarray(ds.hf_dataset[i][key]) for i in rows])


def _check_common(ds: LeRobotDataset, f: h5py.File, meta: dict, derive_reward: bool) -> list[str]:
    """Actions, next.*, episode boundaries, frame indices; returns the traj names in dataset order."""
    names = [f"traj_{e['episode_id']}" for e in meta["episodes"]]
    by_ep = _frames_by_episode(ds)
    assert sorted(by_ep) == list(range(len(names)))
    assert ds.meta.total_frames == sum(f[n]["actions"].shape[0] for n in names)
    for e, name in enumerate(names):
        g, rows = f[name], by_ep[e]
        T = g["actions"].shape[0]
        assert len(rows) == T and rows == list(range(rows[0], rows[0] + T))  # contiguous, exact boundaries
        np.testing.assert_array_equal(_col(ds, "frame_index", rows), np.arange(T))
        np.testing.assert_array_equal(_col(ds, "action", rows), g["actions"][:])
        success = g["success"][:]
        np.testing.assert_array_equal(_col(ds, "next.success", rows), success)
        np.testing.assert_array_equal(_col(ds, "next.done", rows), g["terminated"][:] | g["truncated"][:])
        want_reward = success.astype(np.float32) if derive_reward else g["rewards"][:]
        np.testing.assert_array_equal(_col(ds, "next.reward", rows), want_reward)
    return names


def test_convert_state_file_matches_h5(traj_files, tmp_path):
    h5 = traj_files["state"]
    res = convert_maniskill(h5, tmp_path / "ds", privileged_state=True, progress=False)
    ds = LeRobotDataset("local/state", root=res.root)
    meta = json.loads(h5.with_suffix(".json").read_text())
    with h5py.File(h5) as f:
        names = _check_common(ds, f, meta, derive_reward=False)
        by_ep = _frames_by_episode(ds)
        for e, name in enumerate(names):
            obs = f[name]["obs"][:]  # (T+1, 42): frame t holds obs t, the last obs is dropped
            np.testing.assert_array_equal(_col(ds, "observation.state", by_ep[e]), obs[:-1])
            np.testing.assert_array_equal(_col(ds, "observation.environment_state", by_ep[e]), obs[:-1])
        assert any(f[n]["success"][:].any() for n in names)  # the scripted expert succeeded somewhere
    assert ds.fps == 20 and ds.features["observation.state"]["shape"] == (42,)
    assert set(ds.features) >= {"action", "next.reward", "next.done", "next.success"}
    assert not ds.meta.camera_keys
    env_meta = read_env_metadata(ds.meta)
    assert env_meta["obs_mode"] == "state" and env_meta["control_mode"] == "pd_ee_delta_pos"
    check_env_matches(ds.meta, ManiSkillEnvConfig(obs_mode="state", privileged_state=True))


def test_convert_rgb_state_file_images_exact(traj_files, tmp_path):
    h5 = traj_files["rgb_state"]
    res = convert_maniskill(h5, tmp_path / "ds", use_videos=False, privileged_state=True, progress=False)
    ds = LeRobotDataset("local/rgb_state", root=res.root)
    meta = json.loads(h5.with_suffix(".json").read_text())
    layout = state_layout(TASK)
    with h5py.File(h5) as f:
        names = _check_common(ds, f, meta, derive_reward=False)
        by_ep = _frames_by_episode(ds)
        for e, name in enumerate(names):
            rows, obs = by_ep[e], f[name]["obs"]
            state = obs["state"][:-1]
            proprio = np.concatenate([state[:, layout[k]] for k in PROPRIO_KEYS], axis=1)
            np.testing.assert_array_equal(_col(ds, "observation.state", rows), proprio)
            np.testing.assert_array_equal(_col(ds, "observation.environment_state", rows), state)
            rgb = obs["sensor_data/base_camera/rgb"][:-1]  # (T, H, W, 3) uint8
            for t, i in enumerate(rows):
                img = ds[i]["observation.images.base_camera"]  # (3, H, W) float in [0, 1]
                got = torch.round(img * 255).to(torch.uint8).permute(1, 2, 0).numpy()
                np.testing.assert_array_equal(got, rgb[t])
    assert ds.features["observation.images.base_camera"]["shape"] == (CAM, CAM, 3)
    assert ds.features["observation.state"]["shape"] == (29,)
    check_env_matches(ds.meta, ManiSkillEnvConfig(camera_width=CAM, camera_height=CAM))
    with pytest.raises(ValueError, match="camera_size"):
        check_env_matches(ds.meta, ManiSkillEnvConfig())  # 128x128 env vs a 32x32 dataset


@pytest.mark.parametrize(
    ("vcodec", "streaming", "stream_codec"),
    [("h264", True, "h264"), ("libsvtav1", True, "av1"), ("h264", False, "h264")],
)
def test_convert_rgb_dict_file_video_and_derived_reward(
    traj_files, tmp_path, vcodec, streaming, stream_codec
):
    h5 = traj_files["rgb"]  # obs/agent + obs/extra dicts, dense reward in the file
    writer = WriterOptions(vcodec=vcodec, streaming=streaming)
    res = convert_maniskill(h5, tmp_path / "ds", progress=False, writer=writer)  # video, binary reward
    ds = LeRobotDataset("local/rgb", root=res.root)
    meta = json.loads(h5.with_suffix(".json").read_text())
    with h5py.File(h5) as f:
        names = _check_common(ds, f, meta, derive_reward=True)
        by_ep = _frames_by_episode(ds)
        for e, name in enumerate(names):
            rows, obs = by_ep[e], f[name]["obs"]
            proprio = np.concatenate(
                [obs[k][:-1].reshape(len(rows), -1).astype(np.float32) for k in PROPRIO_KEYS], axis=1
            )
            np.testing.assert_array_equal(_col(ds, "observation.state", rows), proprio)
            rgb = obs["sensor_data/base_camera/rgb"][:-1].astype(np.float32)
            for t, i in enumerate(rows):
                got = ds[i]["observation.images.base_camera"].permute(1, 2, 0).numpy() * 255
                # lossy video: loose check (measured mean error about 4-5 levels on 32x32 frames)
                assert np.abs(got - rgb[t]).mean() < 12
        assert not np.array_equal(
            f[names[0]]["rewards"][:], _col(ds, "next.reward", by_ep[0])
        )  # not the dense
        if streaming:  # per-episode image stats: exact over the episode's frames (0..255 -> 0..1)
            eps = pd.read_parquet(res.root / "meta/episodes/chunk-000/file-000.parquet")
            for e, name in enumerate(names):
                rgb = f[name]["obs/sensor_data/base_camera/rgb"][:-1].reshape(-1, 3).astype(np.float64)
                for stat, want in (("mean", rgb.mean(0)), ("min", rgb.min(0)), ("max", rgb.max(0))):
                    cell = eps[f"stats/observation.images.base_camera/{stat}"].iloc[e]  # 3 x (1, 1)
                    got = np.concatenate([np.ravel(v) for v in cell]).astype(float) * 255
                    np.testing.assert_allclose(got, want, rtol=1e-9, err_msg=stat)
    assert ds.meta.video_keys == ["observation.images.base_camera"]
    assert ds.meta.features["observation.images.base_camera"]["info"]["video.codec"] == stream_codec
    assert read_env_metadata(ds)["reward_mode"] == "sparse"


def test_writer_options_errors_and_cli_flags():
    with pytest.raises(ValueError, match="vcodec='mpeg4'"):
        WriterOptions(vcodec="mpeg4")
    with pytest.raises(ValueError, match="encoder_threads=0"):
        WriterOptions(encoder_threads=0)
    with pytest.raises(ValueError, match="gop=0"):
        WriterOptions(gop=0)
    with pytest.raises(ValueError, match="video_file_mb=0"):
        WriterOptions(video_file_mb=0)
    from lerobot_flowmpc.cli_config import parse_cli
    from lerobot_flowmpc.datasets.cli import CollectConfig, ConvertConfig

    def parse(*flags: str) -> ConvertConfig:
        return parse_cli(ConvertConfig, ["--traj_path=x.h5", "--dataset.root=out", *flags])

    opts = parse("--dataset.writer.vcodec=libsvtav1", "--dataset.writer.preset=8", "--dataset.writer.crf=35")
    assert opts.dataset.writer == WriterOptions(vcodec="libsvtav1", preset=8, crf=35)
    enc = opts.dataset.writer.rgb_encoder()
    assert (enc.vcodec, enc.preset, enc.crf, enc.g) == ("libsvtav1", 8, 35, 2)
    opts = parse("--dataset.writer.encoder_threads=null", "--dataset.writer.streaming=false").dataset.writer
    assert opts.encoder_threads is None and not opts.streaming and opts.video_file_mb == 0.5
    assert parse("--dataset.writer.video_file_mb=3").dataset.writer.video_file_mb == 3.0
    enc = opts.rgb_encoder()  # defaults: fastest x264 preset, at the PSNR of x264's default preset and CRF
    assert (enc.vcodec, enc.preset, enc.crf) == ("h264", "ultrafast", 26)
    # the output dataset options are one config (DatasetOutputConfig) in both dataset CLIs
    out = ["--dataset.root=out", "--dataset.video=false", "--dataset.push_to_hub=true",
           "--dataset.private=true"]
    for cfg in (parse_cli(ConvertConfig, ["--traj_path=x.h5", *out]), parse_cli(CollectConfig, out)):
        assert not cfg.dataset.video and cfg.dataset.push_to_hub and cfg.dataset.private
    cfg = parse()
    assert cfg.dataset.video and not (cfg.dataset.push_to_hub or cfg.dataset.private)
    assert (cfg.dataset.repo_id == "local/maniskill_demos" and cfg.env.obs_mode is None
            and cfg.n_episodes is None)


def test_convert_cli_help_lists_every_option_with_its_default(capsys):
    from lerobot_flowmpc.datasets.cli import convert_main

    with pytest.raises(SystemExit) as err:
        convert_main(["--help"])
    assert err.value.code == 0
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    assert "--config_path" in text
    assert "--traj_path [str] ManiSkill .h5 trajectory file" in text
    assert "--env.reward_mode str sparse: binary" in text and "(default: sparse)" in text
    assert ("--only_successful bool Keep only the episodes successful at their last step. "
            "(default: False)") in text
    for name in ("n_episodes", "env.obs_mode", "env.privileged_state", "dataset.repo_id", "dataset.root",
                 "dataset.video", "dataset.push_to_hub", "dataset.private", "dataset.writer.vcodec",
                 "dataset.writer.gop", "dataset.writer.encoder_threads", "dataset.writer.video_file_mb"):
        assert f"--{name} " in text, name


def test_convert_cli_config_path_gives_the_same_config_as_flags(tmp_path):
    from lerobot_flowmpc.cli_config import parse_cli
    from lerobot_flowmpc.datasets.cli import ConvertConfig

    flags = ["--traj_path=a.h5", "--env.obs_mode=state", "--env.privileged_state=true", "--n_episodes=4",
             "--only_successful=true", "--dataset.root=out", "--dataset.repo_id=me/ds",
             "--dataset.writer.vcodec=libsvtav1"]
    from_flags = parse_cli(ConvertConfig, flags)
    assert from_flags.env.privileged_state and from_flags.n_episodes == 4 and from_flags.only_successful
    config = {"traj_path": "a.h5", "env": {"obs_mode": "state", "privileged_state": True}, "n_episodes": 4,
              "only_successful": True,
              "dataset": {"root": "out", "repo_id": "me/ds", "writer": {"vcodec": "libsvtav1"}}}
    (tmp_path / "convert.json").write_text(json.dumps(config))
    assert parse_cli(ConvertConfig, [f"--config_path={tmp_path / 'convert.json'}"]) == from_flags


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--n_episodes=0"], "--n_episodes must be >= 1 (or null: all), got 0"),
        (["--env.obs_mode=depth"], "--env.obs_mode must be one of ['rgb', 'state'] or null, got 'depth'"),
        (["--env.reward_mode=shaped"], "--env.reward_mode must be one of"),
        (["--dataset.writer.vcodec=mpeg4"], "vcodec='mpeg4' is not supported"),
        (["--only_successful=maybe"], "`only_successful`: Couldn't parse 'maybe'"),
    ],
)
def test_convert_cli_bad_value_is_one_line(traj_files, tmp_path, args, message):
    from lerobot_flowmpc.datasets.cli import convert_main

    with pytest.raises(SystemExit) as err:
        convert_main([f"--traj_path={traj_files['state']}", f"--dataset.root={tmp_path / 'ds'}", *args])
    code = err.value.code
    assert isinstance(code, str) and code.startswith("error: ") and message in code and "\n" not in code
    assert_nothing_left(tmp_path, "ds")
    with pytest.raises(SystemExit, match="^error: --traj_path is required"):
        convert_main([f"--dataset.root={tmp_path / 'ds'}"])


def _copy_traj(src: Path, dst_dir: Path, name: str = "bad") -> Path:
    dst_dir.mkdir(parents=True, exist_ok=True)
    shutil.copy(src, dst_dir / f"{name}.h5")
    shutil.copy(src.with_suffix(".json"), dst_dir / f"{name}.json")
    return dst_dir / f"{name}.h5"


def test_bad_inputs_give_errors_and_leave_nothing(traj_files, tmp_path):
    out = tmp_path / "out"
    out.mkdir()

    def fails(h5: Path, match: str, exc: type[Exception] = ConversionError, **kw) -> None:
        with pytest.raises(exc, match=match):
            convert_maniskill(h5, out / "ds", progress=False, **kw)
        assert_nothing_left(out, "ds")

    # missing obs groups
    h5 = _copy_traj(traj_files["rgb_state"], tmp_path / "a")
    with h5py.File(h5, "a") as f:
        del f["traj_1/obs/sensor_data"]
    fails(h5, "no 'sensor_data/base_camera/rgb'")
    # privileged state asked from a file without the object pose
    fails(traj_files["rgb"], r"lacks \['extra/obj_pose'", privileged_state=True)
    # state-only file when cameras were asked for
    fails(traj_files["state"], "Cameras were asked for", obs_mode="rgb")
    # truncated file: bytes cut off, and a json listing a trajectory the h5 lacks
    h5 = _copy_traj(traj_files["state"], tmp_path / "b")
    data = h5.read_bytes()
    h5.write_bytes(data[: len(data) // 2])
    fails(h5, "truncated or corrupt")
    h5 = _copy_traj(traj_files["state"], tmp_path / "c")
    with h5py.File(h5, "a") as f:
        del f["traj_2"]
    fails(h5, "has no traj_2 although the json lists it")
    # unknown control mode
    h5 = _copy_traj(traj_files["state"], tmp_path / "d")
    meta = json.loads(h5.with_suffix(".json").read_text())
    meta["env_info"]["env_kwargs"]["control_mode"] = "pd_magic"
    for ep in meta["episodes"]:
        ep["control_mode"] = "pd_magic"
    h5.with_suffix(".json").write_text(json.dumps(meta))
    fails(h5, "Unknown control mode 'pd_magic'")
    # missing json
    h5 = _copy_traj(traj_files["state"], tmp_path / "e")
    h5.with_suffix(".json").unlink()
    fails(h5, r"\.json not found")
    # output folder exists: error, and its content is untouched
    (out / "ds").mkdir()
    (out / "ds" / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="already exists"):
        convert_maniskill(traj_files["state"], out / "ds", progress=False)
    assert [p.name for p in (out / "ds").iterdir()] == ["keep.txt"]


def test_failure_mid_write_leaves_nothing(traj_files, tmp_path, monkeypatch):
    calls = {"n": 0}
    real = convert_mod.map_observation

    def flaky(ms_obs, cfg):
        calls["n"] += 1
        if calls["n"] == 3:  # episode 0 is saved and episode 1 added when episode 2 (read ahead) fails
            raise OSError("disk went away")
        return real(ms_obs, cfg)

    monkeypatch.setattr(convert_mod, "map_observation", flaky)
    with pytest.raises(ConversionError, match="disk went away"):
        convert_maniskill(traj_files["state"], tmp_path / "ds", progress=False)
    assert calls["n"] == 3
    assert_nothing_left(tmp_path, "ds")


def test_cli_converts_quietly(traj_files, tmp_path, capfd):
    """The CLI prints its summary line and no per-episode libav / x264 report (LeRobot's video concatenation
    hands logging back to libav after every episode)."""
    from lerobot_flowmpc.datasets.cli import convert_main

    args = [f"--traj_path={traj_files['rgb_state']}", f"--dataset.root={tmp_path / 'ds'}",
            "--dataset.repo_id=local/cli"]
    assert convert_main(args) == 0
    out, err = capfd.readouterr()
    assert "wrote 2 episodes / 16 frames" in out
    assert "libx264" not in err and "Auto-inserting" not in err, err[-2000:]
