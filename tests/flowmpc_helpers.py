"""Tiny FM checkpoints and datasets for the FlowMPC tests (random FM weights: only the API matters)."""

from pathlib import Path

import numpy as np
import torch

from lerobot.configs import FeatureType, PolicyFeature
from lerobot_flowmpc.policies.flow_matching.configuration_flow_matching import FlowMatchingConfig
from lerobot_flowmpc.policies.flow_matching.modeling_flow_matching import FlowMatchingPolicy
from lerobot_flowmpc.policies.flow_matching.processor_flow_matching import (
    make_flow_matching_pre_post_processors,
)

STATE, ACT, CAM = "observation.state", "action", "observation.images.base_camera"
ACTION_DIM, IMG = 4, 32


def write_dataset(
    root: Path,
    state_dim: int,
    with_camera: bool,
    n_episodes: int = 2,
    episode_len: int = 10,
    with_reward: bool = True,
    seed: int = 0,
):
    """LeRobotDataset v3 with the project's features; reward 1 on the last two frames of each episode."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        STATE: {"dtype": "float32", "shape": (state_dim,), "names": None},
        ACT: {"dtype": "float32", "shape": (ACTION_DIM,), "names": None},
    }
    if with_reward:
        features["next.reward"] = {"dtype": "float32", "shape": (1,), "names": None}
        features["next.done"] = {"dtype": "bool", "shape": (1,), "names": None}
        features["next.success"] = {"dtype": "bool", "shape": (1,), "names": None}
    if with_camera:
        features[CAM] = {"dtype": "video", "shape": (IMG, IMG, 3), "names": ["height", "width", "channels"]}
    ds = LeRobotDataset.create(
        repo_id="local/flowmpc_tiny", fps=20, features=features, root=root, use_videos=with_camera
    )
    rng = np.random.default_rng(seed)
    for _ in range(n_episodes):
        state = rng.uniform(-1, 1, state_dim).astype(np.float32)
        for t in range(episode_len):
            action = np.tanh(2 * state[:ACTION_DIM]).astype(np.float32)
            frame = {STATE: state, ACT: action, "task": "pick the cube"}
            if with_reward:
                frame["next.reward"] = np.array([float(t >= episode_len - 2)], dtype=np.float32)
                frame["next.done"] = np.array([t == episode_len - 1])
                frame["next.success"] = np.array([t >= episode_len - 2])
            if with_camera:
                img = np.zeros((IMG, IMG, 3), dtype=np.uint8)
                r = int((state[0] + 1) / 2 * (IMG - 4))
                img[r : r + 4, :, 0] = 255
                frame[CAM] = img
            ds.add_frame(frame)
            state = np.clip(state + 0.1 * np.pad(action, (0, state_dim - ACTION_DIM)), -1, 1).astype(
                np.float32
            )
        ds.save_episode()
    ds.finalize()
    return ds


def fm_config(state_dim: int, with_camera: bool, **kw) -> FlowMatchingConfig:
    inputs = {STATE: PolicyFeature(FeatureType.STATE, (state_dim,))}
    if with_camera:
        inputs[CAM] = PolicyFeature(FeatureType.VISUAL, (3, IMG, IMG))
    args = dict(
        device="cpu",
        input_features=inputs,
        output_features={ACT: PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
        horizon=4,
        n_action_steps=2,
        down_dims=(16, 32),
        time_embed_dim=16,
        vision_backbone="small_conv",
        small_conv_channels=(8, 8),
        spatial_softmax_num_keypoints=4,
        crop_shape=(28, 28),
        num_inference_steps=2,
        push_to_hub=False,
    )
    args.update(kw)
    return FlowMatchingConfig(**args)


def fake_stats(state_dim: int, with_camera: bool, offset: float = 0.0) -> dict[str, dict[str, torch.Tensor]]:
    """Normalizer statistics with distinct values (``offset`` tells two sets apart)."""
    stats = {
        STATE: {
            "min": torch.full((state_dim,), -1.0 - offset),
            "max": torch.full((state_dim,), 1.0 + offset),
        },
        ACT: {
            "min": torch.full((ACTION_DIM,), -2.0 - offset),
            "max": torch.full((ACTION_DIM,), 2.0 + offset),
        },
    }
    if with_camera:
        stats[CAM] = {"mean": torch.full((3, 1, 1), 0.5 + offset), "std": torch.full((3, 1, 1), 0.25)}
    return stats


def save_fm_checkpoint(
    out: Path, state_dim: int, with_camera: bool, stats: dict | None = None, seed: int = 0
) -> Path:
    """Save a (randomly initialised) FM policy with its processors (``stats`` or fake ones)."""
    torch.manual_seed(seed)
    cfg = fm_config(state_dim, with_camera)
    policy = FlowMatchingPolicy(cfg)
    policy.save_pretrained(out)
    pre, post = make_flow_matching_pre_post_processors(cfg, stats or fake_stats(state_dim, with_camera))
    pre.save_pretrained(out)
    post.save_pretrained(out)
    return out
