"""Tiny LeRobotDataset (v3) for the flow_matching tests, written through LeRobot's own writer API.

Feature names follow the project's dataset layout: ``observation.state``, optional
``observation.images.base_camera`` (video), ``action``, ``next.reward``, ``next.done``, ``next.success``.
"""

from pathlib import Path

import numpy as np

STATE_DIM = 6
ACTION_DIM = 4
CAMERA = "base_camera"


def make_tiny_dataset(
    root: Path,
    *,
    with_camera: bool,
    n_episodes: int = 2,
    episode_len: int = 12,
    image_size: int = 32,
    repo_id: str = "local/fm_tiny",
    seed: int = 0,
    state_dim: int = STATE_DIM,
    action_dim: int = ACTION_DIM,
):
    """Write a dataset whose action is a smooth function of the state (so there is something to learn)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (state_dim,), "names": None},
        "action": {"dtype": "float32", "shape": (action_dim,), "names": None},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
    }
    if with_camera:
        features[f"observation.images.{CAMERA}"] = {
            "dtype": "video",
            "shape": (image_size, image_size, 3),
            "names": ["height", "width", "channels"],
        }
    ds = LeRobotDataset.create(repo_id=repo_id, fps=20, features=features, root=root, use_videos=with_camera)
    rng = np.random.default_rng(seed)
    for _ in range(n_episodes):
        state = rng.uniform(-1, 1, state_dim).astype(np.float32)
        for t in range(episode_len):
            action = np.tanh(np.resize(state, action_dim) * 2.0).astype(np.float32)
            done = t == episode_len - 1
            frame = {
                "observation.state": state,
                "action": action,
                "next.reward": np.array([float(done)], dtype=np.float32),
                "next.done": np.array([done]),
                "next.success": np.array([done]),
                "task": "pick the cube",
            }
            if with_camera:
                img = np.zeros((image_size, image_size, 3), dtype=np.uint8)
                r = int((state[0] + 1) / 2 * (image_size - 4))
                img[r : r + 4, :, 0] = 255  # a red bar whose row encodes state[0]
                img[:, :, 2] = rng.integers(0, 40, (image_size, image_size), dtype=np.uint8)
                frame[f"observation.images.{CAMERA}"] = img
            ds.add_frame(frame)
            state = (state + 0.1 * action.mean() + rng.normal(0, 0.02, state_dim)).astype(np.float32)
        ds.save_episode()
    ds.finalize()
    return ds
