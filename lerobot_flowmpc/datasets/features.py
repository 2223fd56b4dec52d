"""The LeRobotDataset feature spec of a ManiSkill env configuration (`lerobot_features`) and one frame in that
layout (`lerobot_frame`). The per-frame reward / done / success feature names are LeRobot's own constants,
re-exported here."""

from __future__ import annotations

from typing import Any

import numpy as np

from lerobot.utils.constants import ACTION, DONE, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE, REWARD, SUCCESS


def lerobot_features(env_cfg: Any, use_videos: bool = True) -> dict[str, dict]:
    """LeRobotDataset features for `env_cfg`: cameras, state, optional privileged state, action, next.*."""
    img_dtype = "video" if use_videos else "image"
    features: dict[str, dict] = {}
    for cam in env_cfg.cameras:
        features[f"{OBS_IMAGES}.{cam}"] = {
            "dtype": img_dtype,
            "shape": (env_cfg.camera_height, env_cfg.camera_width, 3),
            "names": ["height", "width", "channels"],
        }
    features[OBS_STATE] = {"dtype": "float32", "shape": (env_cfg.agent_pos_dim,), "names": None}
    if env_cfg.privileged_state:
        features[OBS_ENV_STATE] = {"dtype": "float32", "shape": (env_cfg.state_dim,), "names": None}
    features[ACTION] = {"dtype": "float32", "shape": (env_cfg.action_dim,), "names": None}
    features[REWARD] = {"dtype": "float32", "shape": (1,), "names": None}
    features[DONE] = {"dtype": "bool", "shape": (1,), "names": None}
    features[SUCCESS] = {"dtype": "bool", "shape": (1,), "names": None}
    return features


def lerobot_frame(task: str, state: Any, images: dict[str, Any], env_state: Any | None, action: Any,
                  reward: Any, done: Any, success: Any) -> dict[str, Any]:
    """One frame of a `lerobot_features` dataset, for `add_frame`: observation t (proprioceptive state (S,),
    camera images {cam: (H, W, 3) uint8}, privileged state (D,) or None), action t (A,) and its outcome
    (reward, done, success, each stored as shape (1,))."""
    frame: dict[str, Any] = {"task": task, OBS_STATE: state}
    for cam, image in images.items():
        frame[f"{OBS_IMAGES}.{cam}"] = image
    if env_state is not None:
        frame[OBS_ENV_STATE] = env_state
    frame[ACTION] = action
    frame[REWARD] = np.asarray(reward, dtype=np.float32).reshape(1)
    frame[DONE] = np.asarray(done, dtype=bool).reshape(1)
    frame[SUCCESS] = np.asarray(success, dtype=bool).reshape(1)
    return frame


__all__ = ["DONE", "REWARD", "SUCCESS", "lerobot_features", "lerobot_frame"]
