"""The env metadata sidecar `meta/maniskill_env.json` of a dataset, and the check that an env matches it.

LeRobot's `info.json` is a typed dataclass that drops unknown keys, so the env description lives next to
it inside `meta/`, which LeRobot always downloads and `push_to_hub` uploads: env id, obs/control/reward
mode, camera size, privileged state, fps, source. `check_env_matches(dataset_meta, env_cfg)` raises a clear
`ValueError` when an env does not match the env a dataset was recorded in (for training / evaluation).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

ENV_META_FILE = "meta/maniskill_env.json"
# Keys of the sidecar that must agree between a dataset and an env.
MATCH_KEYS: tuple[str, ...] = ("env_id", "obs_mode", "control_mode", "reward_mode", "camera_size", "fps")


def env_metadata(env_cfg: Any, source: str, **extra: Any) -> dict[str, Any]:
    """The sidecar dict describing the env of `env_cfg` (a `ManiSkillEnvConfig`)."""
    cams = list(env_cfg.cameras)
    meta = {
        "env_id": env_cfg.task,
        "obs_mode": env_cfg.obs_mode,
        "control_mode": env_cfg.control_mode,
        "reward_mode": env_cfg.reward_mode,
        # [height, width] of every camera; None when the obs mode has no camera.
        "camera_size": [env_cfg.camera_height, env_cfg.camera_width] if cams else None,
        "cameras": cams,
        "privileged_state": bool(env_cfg.privileged_state),
        "fps": int(env_cfg.fps),
        "episode_length": int(env_cfg.episode_length),
        "source": source,
    }
    if env_cfg.task == "PickSingleYCB-v1":  # which objects: ManiSkill's YCB set or the generated stand-ins
        from lerobot_flowmpc.envs.ycb_standin import object_set

        meta["object_set"] = object_set(env_cfg.task)
    meta.update(extra)
    return meta


def write_env_metadata(root: str | Path, meta: dict[str, Any]) -> None:
    """Write the sidecar into the dataset at `root`."""
    path = Path(root) / ENV_META_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(meta, indent=2) + "\n")


def read_env_metadata(dataset_meta: Any) -> dict[str, Any]:
    """Sidecar of a dataset given as a dict, a dataset root path, or anything with a `.root` (LeRobotDataset,
    LeRobotDatasetMetadata)."""
    if isinstance(dataset_meta, dict):
        return dataset_meta
    root = Path(getattr(dataset_meta, "root", dataset_meta))
    path = root / ENV_META_FILE
    if not path.is_file():
        raise ValueError(
            f"Dataset at {root} has no {ENV_META_FILE}, so its env is unknown; record it with "
            "flowmpc-collect or convert it with flowmpc-convert (datasets_scripts/ in a checkout)."
        )
    return json.loads(path.read_text())


def check_env_matches(dataset_meta: Any, env_cfg: Any) -> None:
    """Raise `ValueError` naming every difference between a dataset's recorded env and `env_cfg`.

    `dataset_meta`: LeRobotDataset / LeRobotDatasetMetadata / dataset root / sidecar dict.
    `env_cfg`: a `ManiSkillEnvConfig`. Privileged state only has to be present in the dataset when the env
    asks for it (a dataset with it still trains a policy that does not use it).
    """
    recorded = read_env_metadata(dataset_meta)
    wanted = env_metadata(env_cfg, source="env")
    flag = {"env_id": "task", "camera_size": "camera_height/--env.camera_width"}
    problems = []
    for key in MATCH_KEYS:
        if key == "fps" and key not in recorded:  # sidecars written before fps was recorded
            continue
        if recorded.get(key) != wanted[key]:
            problems.append(
                f"{key}: dataset {recorded.get(key)!r} vs env {wanted[key]!r} (--env.{flag.get(key, key)})"
            )
    if "object_set" in recorded and recorded["object_set"] != wanted.get("object_set"):
        problems.append(f"object_set: dataset {recorded['object_set']!r} vs env {wanted.get('object_set')!r} "
                        "(MS_ASSET_DIR: the folder holding the stand-in objects or ManiSkill's YCB assets)")
    if wanted["privileged_state"] and not recorded.get("privileged_state", False):
        problems.append("privileged_state: env wants observation.environment_state, the dataset has none")
    if problems:
        raise ValueError(
            "Env does not match the dataset it is used with: "
            + "; ".join(problems)
            + ". Fix: set the env options to the dataset's values or use a dataset recorded in this env."
        )


__all__ = [
    "ENV_META_FILE",
    "MATCH_KEYS",
    "check_env_matches",
    "env_metadata",
    "read_env_metadata",
    "write_env_metadata",
]
