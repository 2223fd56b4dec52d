"""Shared test inputs: a tiny LeRobotDataset and a tiny (untrained) flow_matching checkpoint.

Builders (one of each):
- ``write_dataset``: a LeRobotDataset v3 with the project's features, recorded either from a toy system
  (default; any state size, optional camera) or from random actions in a real ManiSkill env (``env=``).
- ``save_fm_checkpoint``: a seeded, untrained tiny FM policy with its pre/post processors in LeRobot's
  checkpoint layout; features and statistics from a dataset (as ``lerobot-train`` does) or from sizes
  (fake statistics).

``load_benchmark(script)``: a script of benchmarks/ as a module, for tests of its functions.

Fixtures (session-scoped factories: each distinct input is built once per test session):
``tiny_dataset(**kw)``, ``fm_checkpoint(**kw)`` and ``fake_stats``. What they return is shared: treat it as
read-only and copy it (``shutil.copytree``) before changing or deleting it.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

STATE, ACT, CAM = OBS_STATE, ACTION, f"{OBS_IMAGES}.base_camera"
ACTION_DIM, IMG = 4, 32  # PickCube-v1's pd_ee_delta_pos action size; toy camera frames are IMG x IMG
TOY_FPS, TOY_TASK = 20, "pick the cube"
BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def load_benchmark(script: str):
    """The benchmark script (``"paired_runs.py"``) as a module named after it (sys.path as it was before)."""
    path = BENCHMARKS / script
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[path.stem] = module  # as an import does: dataclasses resolve string annotations through it
    before = list(sys.path)
    try:
        spec.loader.exec_module(module)
    finally:
        sys.path[:] = before  # some scripts add tests/ or benchmarks/ to import their helpers
    return module


# ------------------------------------------------------------------------------------------------ dataset
def _toy_episode(rng: np.random.Generator, state_dim: int, episode_len: int, with_camera: bool):
    """x' = clip(x + 0.1 pad(a)), a = tanh(2 x[:A]); success (reward 1) on the last two frames."""
    state = rng.uniform(-1, 1, state_dim).astype(np.float32)
    for t in range(episode_len):
        action = np.tanh(2 * state[:ACTION_DIM]).astype(np.float32)
        success = t >= episode_len - 2
        frame = {STATE: state, ACT: action, "reward": float(success), "success": success}
        if with_camera:  # a red bar whose row follows state[0]
            img = np.zeros((IMG, IMG, 3), dtype=np.uint8)
            r = int((state[0] + 1) / 2 * (IMG - 4))
            img[r : r + 4, :, 0] = 255
            frame[CAM] = img
        yield frame
        state = np.clip(state + 0.1 * np.pad(action, (0, state_dim - ACTION_DIM)), -1, 1).astype(np.float32)


def _env_episode(env, rng: np.random.Generator, seed: int, episode_len: int, action_dim: int):
    """Uniform random actions in a real ManiSkill env from reset(seed)."""
    obs, _ = env.reset(seed=seed)
    for _ in range(episode_len):
        action = rng.uniform(-1, 1, action_dim).astype(np.float32)
        nxt, reward, _, _, info = env.step(action)
        yield {STATE: obs["agent_pos"].astype(np.float32), ACT: action, "reward": float(reward),
               "success": bool(info["is_success"])}
        obs = nxt


def write_dataset(
    root: Path,
    state_dim: int | None = None,
    with_camera: bool = False,
    *,
    env=None,
    n_episodes: int = 2,
    episode_len: int = 10,
    with_reward: bool = True,
    seed: int = 0,
    repo_id: str = "local/flowmpc_tiny",
    camera_as_video: bool = True,
):
    """Write a LeRobotDataset v3 (observation.state, action, next.reward/done/success unless
    ``with_reward=False``, and ``observation.images.base_camera`` with ``with_camera``: video, or PNG images
    with ``camera_as_video=False``).

    Frames come from the toy system of ``_toy_episode`` (``state_dim`` >= 4 needed), or, with ``env`` (a
    ``ManiSkillEnvConfig`` with obs_mode="state"), from random actions in that env: episode e starts at
    reset(seed + e). ``next.done`` marks the last frame of every episode.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if env is None:
        if state_dim is None or state_dim < ACTION_DIM:
            raise ValueError(f"the toy system needs state_dim >= {ACTION_DIM}, got {state_dim} (or pass env)")
        action_dim, fps, task = ACTION_DIM, TOY_FPS, TOY_TASK
    else:
        if with_camera or env.obs_mode != "state" or state_dim not in (None, env.agent_pos_dim):
            raise ValueError("write_dataset records env episodes with obs_mode='state' only: pass env alone")
        state_dim, action_dim, fps, task = env.agent_pos_dim, env.action_dim, env.fps, env.task_description

    features = {
        STATE: {"dtype": "float32", "shape": (state_dim,), "names": None},
        ACT: {"dtype": "float32", "shape": (action_dim,), "names": None},
    }
    if with_reward:
        features["next.reward"] = {"dtype": "float32", "shape": (1,), "names": None}
        features["next.done"] = {"dtype": "bool", "shape": (1,), "names": None}
        features["next.success"] = {"dtype": "bool", "shape": (1,), "names": None}
    if with_camera:
        features[CAM] = {"dtype": "video" if camera_as_video else "image", "shape": (IMG, IMG, 3),
                         "names": ["height", "width", "channels"]}
    ds = LeRobotDataset.create(repo_id=repo_id, fps=fps, features=features, root=root,
                               use_videos=with_camera and camera_as_video)
    rng = np.random.default_rng(seed)
    live_env = None
    if env is not None:
        from lerobot_flowmpc.envs.maniskill import make_single_env

        live_env = make_single_env(env)
    try:
        for e in range(n_episodes):
            if live_env is None:
                frames = _toy_episode(rng, state_dim, episode_len, with_camera)
            else:
                frames = _env_episode(live_env, rng, seed + e, episode_len, action_dim)
            for t, f in enumerate(frames):
                frame = {STATE: f[STATE], ACT: f[ACT], "task": task}
                if with_reward:
                    frame["next.reward"] = np.array([f["reward"]], dtype=np.float32)
                    frame["next.done"] = np.array([t == episode_len - 1])
                    frame["next.success"] = np.array([f["success"]])
                if with_camera:
                    frame[CAM] = f[CAM]
                ds.add_frame(frame)
            ds.save_episode()
    finally:
        if live_env is not None:
            live_env.close()
    ds.finalize()
    return ds


# ---------------------------------------------------------------------------------------------- FM checkpoint
def fm_config(state_dim: int | None = None, with_camera: bool = False, **overrides):
    """The tiny FM config (U-Net 16/32, chunks of 4 executing 2, 2 Euler steps, small_conv encoder).

    Without ``state_dim`` the features are left empty (``make_policy`` fills them from a dataset)."""
    from lerobot_flowmpc.policies.flow_matching.configuration_flow_matching import FlowMatchingConfig

    args: dict[str, Any] = dict(
        device="cpu",
        horizon=4,
        n_action_steps=2,
        down_dims=(16, 32),
        time_embed_dim=16,
        vision_backbone="small_conv",
        small_conv_channels=(8, 8),
        spatial_softmax_num_keypoints=4,
        crop_shape=(IMG - 4, IMG - 4),
        num_inference_steps=2,
        push_to_hub=False,
    )
    if state_dim is not None:
        inputs = {STATE: PolicyFeature(FeatureType.STATE, (state_dim,))}
        if with_camera:
            inputs[CAM] = PolicyFeature(FeatureType.VISUAL, (3, IMG, IMG))
        args["input_features"] = inputs
        args["output_features"] = {ACT: PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))}
    args.update(overrides)
    return FlowMatchingConfig(**args)


def fake_stats(state_dim: int, with_camera: bool, offset: float = 0.0) -> dict[str, dict[str, torch.Tensor]]:
    """Normalizer statistics: state in [-1, 1], action in [-2, 2], camera mean 0.5 / std 0.25, each
    min/max/mean moved by ``offset`` (tells two sets apart)."""
    stats = {
        STATE: {"min": torch.full((state_dim,), -1 - offset), "max": torch.full((state_dim,), 1 + offset)},
        ACT: {"min": torch.full((ACTION_DIM,), -2 - offset), "max": torch.full((ACTION_DIM,), 2 + offset)},
    }
    if with_camera:
        stats[CAM] = {"mean": torch.full((3, 1, 1), 0.5 + offset), "std": torch.full((3, 1, 1), 0.25)}
    return stats


def save_fm_checkpoint(
    out: Path,
    state_dim: int | None = None,
    with_camera: bool = False,
    *,
    dataset=None,
    stats: dict | None = None,
    seed: int = 0,
    **overrides,
) -> Path:
    """Save an untrained FM policy (weights from torch.manual_seed(seed)) with its processors to ``out``.

    With ``dataset``: features from its metadata through LeRobot's ``make_policy`` and its statistics (what
    ``lerobot-train`` does); otherwise the features of ``state_dim`` / ``with_camera``. ``stats`` replaces
    the statistics (default: the dataset's, else ``fake_stats``)."""
    from lerobot.policies import make_policy

    from lerobot_flowmpc.policies.flow_matching.modeling_flow_matching import FlowMatchingPolicy
    from lerobot_flowmpc.policies.flow_matching.processor_flow_matching import (
        make_flow_matching_pre_post_processors,
    )

    if (dataset is None) == (state_dim is None):
        raise ValueError("save_fm_checkpoint needs either dataset or state_dim, not both")
    torch.manual_seed(seed)
    if dataset is not None:
        cfg = fm_config(**overrides)
        policy = make_policy(cfg, ds_meta=dataset.meta)
        stats = stats or dataset.meta.stats
    else:
        cfg = fm_config(state_dim, with_camera, **overrides)
        policy = FlowMatchingPolicy(cfg)
        stats = stats or fake_stats(state_dim, with_camera)
    pre, post = make_flow_matching_pre_post_processors(cfg, stats)
    for obj in (policy, pre, post):
        obj.save_pretrained(out)
    return out


# ------------------------------------------------------------------------------------------------ fixtures
def save_flowmpc_checkpoint(fm_checkpoint, d_s: int, ckpt: Path, **overrides):
    """A small FlowMPC checkpoint (untrained world model, processors saved) over a state-only toy FM;
    ``overrides``: other FlowMPCConfig fields."""
    from lerobot_flowmpc.policies.flowmpc.configuration_flowmpc import FlowMPCConfig
    from lerobot_flowmpc.policies.flowmpc.modeling_flowmpc import FlowMPCPolicy
    from lerobot_flowmpc.policies.flowmpc.processor_flowmpc import make_flowmpc_pre_post_processors

    cfg = FlowMPCConfig(fm_policy_path=str(fm_checkpoint(state_dim=d_s, with_camera=False)), device="cpu",
                        hidden_dim=32, num_layers=1, num_q=2, push_to_hub=False, **overrides)
    FlowMPCPolicy(cfg).save_pretrained(ckpt)
    for processor in make_flowmpc_pre_post_processors(cfg):
        processor.save_pretrained(ckpt)
    return cfg, ckpt


def assert_nothing_left(parent: Path, name: str) -> None:
    """Neither ``parent/name`` nor a temporary folder of an atomic write to it is there."""
    assert not (parent / name).exists()
    assert [p.name for p in parent.iterdir() if p.name.startswith(f".{name}.tmp")] == []


def _cached(tmp_path_factory, name: str, build):
    cache: dict[str, Any] = {}

    def get(**kw):
        key = repr(sorted((k, str(v.root) if k == "dataset" else v) for k, v in kw.items()))
        if key not in cache:
            cache[key] = build(tmp_path_factory.mktemp(name) / name, **kw)
        return cache[key]

    return get


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """``tiny_dataset(**kw)``: the LeRobotDataset of ``write_dataset(root, **kw)``, written once per kw."""
    return _cached(tmp_path_factory, "dataset", write_dataset)


@pytest.fixture(scope="session")
def fm_checkpoint(tmp_path_factory):
    """``fm_checkpoint(**kw)``: the directory of ``save_fm_checkpoint(out, **kw)``, saved once per kw."""
    return _cached(tmp_path_factory, "fm", save_fm_checkpoint)


@pytest.fixture(scope="session", name="fake_stats")
def fake_stats_fixture():
    """The ``fake_stats(state_dim, with_camera, offset=0.0)`` function (what ``fm_checkpoint`` normalizes by
    when no dataset is given)."""
    return fake_stats
