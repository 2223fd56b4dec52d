"""Pieces shared by demo collection and trajectory conversion.

- `lerobot_features`: the LeRobotDataset feature spec of a ManiSkill env configuration.
- Env metadata sidecar `meta/maniskill_env.json` (LeRobot's `info.json` is a typed dataclass that drops
  unknown keys, so the env description lives next to it inside `meta/`, which LeRobot always downloads
  and `push_to_hub` uploads): env id, obs/control/reward mode, camera size, privileged state, fps, source.
- `check_env_matches(dataset_meta, env_cfg)`: raises a clear `ValueError` when an env does not match the
  env a dataset was recorded in (for training / evaluation to call).
- `atomic_output_dir`: write a dataset into a temporary sibling folder and rename it at the end, so a
  failed run leaves nothing behind and never touches an existing folder.
"""

from __future__ import annotations

import contextlib
import json
import logging
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

logger = logging.getLogger(__name__)

ENV_META_FILE = "meta/maniskill_env.json"
# Keys of the sidecar that must agree between a dataset and an env.
MATCH_KEYS: tuple[str, ...] = ("env_id", "obs_mode", "control_mode", "reward_mode", "camera_size")
REWARD = "next.reward"
DONE = "next.done"
SUCCESS = "next.success"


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
    meta.update(extra)
    return meta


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
            "datasets_scripts/collect_demos.py or convert it with datasets_scripts/convert_maniskill.py."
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
        if recorded.get(key) != wanted[key]:
            problems.append(
                f"{key}: dataset {recorded.get(key)!r} vs env {wanted[key]!r} (--env.{flag.get(key, key)})"
            )
    if wanted["privileged_state"] and not recorded.get("privileged_state", False):
        problems.append("privileged_state: env wants observation.environment_state, the dataset has none")
    if problems:
        raise ValueError(
            "Env does not match the dataset it is used with: "
            + "; ".join(problems)
            + ". Fix: set the env options to the dataset's values or use a dataset recorded in this env."
        )


@contextlib.contextmanager
def atomic_output_dir(final: str | Path) -> Iterator[Path]:
    """Yield a not-yet-existing temp path next to `final`; rename it to `final` on success,
    delete it on error.

    Raises `FileExistsError` up front when `final` exists (never overwrites or merges).
    """
    final = Path(final)
    if final.exists():
        raise FileExistsError(
            f"Output folder {final} already exists; pick another --root or remove it first."
        )
    final.parent.mkdir(parents=True, exist_ok=True)
    holder = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=final.parent))
    tmp = holder / final.name  # LeRobot creates the dataset root itself (it must not exist yet)
    try:
        yield tmp
        if final.exists():
            raise FileExistsError(
                f"Output folder {final} appeared while writing; kept the new data out of it."
            )
        tmp.rename(final)
    finally:
        shutil.rmtree(holder, ignore_errors=True)


def abandon_dataset(ds: Any) -> None:
    """Stop a half-written dataset's encoder threads and writers (its folder is deleted afterwards)."""
    try:
        if ds.writer is not None:
            ds.writer.cancel_pending_videos()
        ds.finalize()
    except Exception:  # noqa: BLE001 - best effort: the folder is being discarded
        logger.debug("cleanup of an abandoned dataset failed", exc_info=True)
