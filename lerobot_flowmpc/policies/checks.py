"""Checks both policies run on what they are given, each failing with one line that names the problem and the
fix: a dataset whose statistics are NaN/inf (naming the episodes that hold such values; checked when the
policy is built, before the first step), rewards outside [0, 1] for the world model's reward head, a
training batch with NaN/inf values, a loss that turned non-finite (raised before the optimizer step, so no
checkpoint with NaN weights is ever written), and a checkpoint loaded for features of other shapes (e.g.
`lerobot-eval` on an env with another control mode)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch
from torch import Tensor

from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE, REWARD

from lerobot_flowmpc import compat
from lerobot_flowmpc.envs.configuration_maniskill import CONTROL_MODE_ACTION_DIM

# Float batch entries checked for NaN/inf (images are left out: uint8 on disk, cheap to trust).
CHECKED_KEYS: tuple[str, ...] = (OBS_STATE, OBS_ENV_STATE, ACTION, REWARD)


class NonFiniteTrainingError(RuntimeError):
    """NaN/inf in a training batch or loss; the message names the dataset episodes and the fix."""


def _batch_rows(batch: dict, rows: Tensor) -> str:
    """'episodes [3, 7] (dataset frames [120, 455])' for the batch rows `rows` (B,) bool, as far as known."""
    parts = []
    for key, name in (("episode_index", "episodes"), ("index", "dataset frames")):
        value = batch.get(key)
        if isinstance(value, Tensor) and value.shape[:1] == rows.shape:
            parts.append(f"{name} {sorted({int(v) for v in value.reshape(len(rows), -1)[rows, 0]})}")
    return " ".join(parts) or f"batch rows {rows.nonzero().flatten().tolist()}"


def nonfinite_episodes(root: str | Path, keys: list[str]) -> list[int]:
    """Episodes of the LeRobotDataset at `root` whose frames hold NaN/inf in one of `keys` (its data
    files)."""
    bad: set[int] = set()
    for path in sorted(Path(root).glob("data/**/*.parquet")):
        table = pq.read_table(path, columns=[k for k in keys if k in pq.read_schema(path).names]
                              + ["episode_index"])
        episode = table.column("episode_index").to_numpy()
        for key in table.column_names[:-1]:
            values = np.stack(table.column(key).to_numpy(zero_copy_only=False)).reshape(len(episode), -1)
            bad.update(int(e) for e in np.unique(
                episode[~np.isfinite(values.astype(np.float64)).all(axis=1)]))
    return sorted(bad)


def check_dataset_stats(dataset_meta, policy: str) -> None:
    """Raise `ValueError` when the statistics of a `CHECKED_KEYS` feature are NaN/inf (every normalized
    value would be NaN), naming the episodes that hold such values."""
    if dataset_meta is None or not getattr(dataset_meta, "stats", None):
        return
    bad = [
        key for key in CHECKED_KEYS if key in dataset_meta.stats
        and not all(np.isfinite(np.asarray(v, dtype=np.float64)).all()
                    for v in dataset_meta.stats[key].values())
    ]
    if bad:
        episodes = nonfinite_episodes(dataset_meta.root, bad)
        raise ValueError(
            f"{policy}: the dataset {dataset_meta.repo_id} at {dataset_meta.root} holds NaN/inf in {bad} "
            f"(episodes {episodes}), so its normalization statistics are NaN: re-create the dataset without "
            "them (the project's converter and collector refuse such values)"
        )


def check_reward_range(dataset_meta, policy: str) -> None:
    """Raise `ValueError` when the dataset's `next.reward` leaves [0, 1]: the world model's reward head is a
    BCE on the reward as a probability (binary, or ManiSkill's normalized_dense), which other values break."""
    if dataset_meta is None or REWARD not in (getattr(dataset_meta, "stats", None) or {}):
        return
    stats = dataset_meta.stats[REWARD]
    low, high = float(np.min(stats["min"])), float(np.max(stats["max"]))
    if low < 0.0 or high > 1.0:
        raise ValueError(
            f"{policy}: the dataset {dataset_meta.repo_id} has {REWARD} in [{low:g}, {high:g}], but the "
            "world model's reward head (BCE) needs rewards in [0, 1]: record it with "
            "--env.reward_mode=sparse or --env.reward_mode=normalized_dense"
        )


def check_finite_batch(batch: dict, policy: str) -> None:
    """Raise `NonFiniteTrainingError` when a float entry of `CHECKED_KEYS` holds NaN/inf (one device sync per
    batch: this runs at every training step)."""
    values = {k: v for k in CHECKED_KEYS
              if isinstance(v := batch.get(k), Tensor) and v.is_floating_point()}
    if not values or bool(torch.stack([torch.isfinite(v).all() for v in values.values()]).all()):
        return
    for key, value in values.items():
        rows = ~torch.isfinite(value.reshape(value.shape[0], -1)).all(dim=1)  # (B,)
        if bool(rows.any()):
            raise NonFiniteTrainingError(
                f"{policy}: the training batch's '{key}' holds NaN/inf ({_batch_rows(batch, rows)}): the "
                "dataset is corrupt there; re-create it (the project's converter and collector refuse such "
                "values) or drop those episodes"
            )


def check_finite_loss(loss: Tensor, batch: dict, policy: str) -> None:
    """Raise `NonFiniteTrainingError` when `loss` (any shape) holds NaN/inf: before backward and the step."""
    if bool(torch.isfinite(loss).all()):
        return
    check_finite_batch(batch, policy)  # a corrupt input is the likelier cause: name its episodes
    flat = loss.detach().flatten()
    raise NonFiniteTrainingError(
        f"{policy}: the training loss became {flat[~torch.isfinite(flat)][0].item()} on finite inputs "
        "(the run diverged); stopped before the update so no checkpoint holds NaN weights: "
        "lower --policy.optimizer_lr or resume from the last checkpoint"
    )


def check_observation(batch: dict, input_features: dict, policy: str) -> None:
    """Raise `ValueError` when an observation lacks an input the policy reads (e.g. `lerobot-eval` of an RGB
    policy on an env without a camera)."""
    missing = [key for key in input_features if key not in batch]
    if missing:
        raise ValueError(
            f"{policy}: the observation lacks {missing} that the policy reads (it has "
            f"{sorted(k for k in batch if k.startswith('observation'))}): evaluate on an env that gives "
            "them, for maniskill the obs mode, camera and privileged state the policy was trained with "
            "(--env.obs_mode=rgb for a camera, --env.privileged_state=true for the environment state)"
        )


def _hint(key: str, shape: tuple[int, ...]) -> str:
    """The env setting that gives `key` this shape, as far as this package knows it."""
    if key == ACTION:
        modes = [m for m, dim in CONTROL_MODE_ACTION_DIM.items() if (dim,) == shape]
        return f"--env.control_mode={' or '.join(modes)}" if modes else "its training data's action space"
    return "its training data's --env.obs_mode / camera size / privileged_state"


def check_checkpoint_fits(pretrained_name_or_path: str | Path, config) -> None:
    """Raise `ValueError` when `config` (built for this run: `lerobot-eval` sets its action feature from the
    env) gives a feature another shape than the checkpoint's own config.json."""
    if config is None:
        return
    saved = compat.read_policy_config(pretrained_name_or_path)
    for name in ("output_features", "input_features"):
        mine = getattr(config, name) or {}
        for key, ft in (getattr(saved, name) or {}).items():
            if key in mine and tuple(mine[key].shape) != tuple(ft.shape):
                raise ValueError(
                    f"the checkpoint {str(pretrained_name_or_path)!r} was trained with '{key}' of shape "
                    f"{tuple(ft.shape)} but this run gives {tuple(mine[key].shape)} "
                    "(from the env or dataset): "
                    f"use the settings it was trained with ({_hint(key, tuple(ft.shape))})"
                )
