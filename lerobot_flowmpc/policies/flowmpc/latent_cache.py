"""The FM visual latent cached per dataset frame (paper, stage 4: the expert trajectories "preprocessed by the
FM policy's visual encoder"), so world-model training never re-encodes images.

A cached dataset (written by ``python -m lerobot_flowmpc.datasets.latents``) holds the float32 feature
``observation.fm_latent`` (viz_dim,) = the frozen FM encoder's latent of each frame, normalized as the FM's
preprocessor normalizes images and encoded in eval mode (center crop: deterministic). The sidecar
``meta/fm_latent.json`` records the FM checkpoint and ``encoder_hash`` of its encoder, which a FlowMPC
policy compares with its own embedded FM when it is built on that dataset.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from lerobot.utils.constants import OBS_STATE

# The cached latent's dataset feature; an ``observation.*`` key, so LeRobot slices it like the state.
FM_LATENT = "observation.fm_latent"
# Sidecar next to ``meta/info.json``: which FM encoder produced the latent.
LATENT_META_FILE = "meta/fm_latent.json"


def encoder_hash(fm: nn.Module) -> str:
    """sha256 (first 16 hex digits) of an FM policy's visual encoder: the weights eval-mode encoding runs (the
    EMA's when the FM keeps one) and the image pipeline settings (camera keys, resize, crop) that shape the
    latent."""
    cfg = fm.config
    h = hashlib.sha256()
    settings = (list(fm.image_keys), cfg.resize_shape, cfg.crop_shape,
                cfg.use_separate_rgb_encoder_per_camera)
    h.update(repr(settings).encode())
    encoder, ema = getattr(fm, "rgb_encoder", None), getattr(fm, "ema", None)
    if ema is not None and "rgb_encoder" in ema.copies:
        encoder = ema["rgb_encoder"]  # the same state-dict keys: hashes of FMs without an EMA are unchanged
    for name, t in sorted((encoder.state_dict() if encoder is not None else {}).items()):
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()[:16]


def latent_metadata(fm: nn.Module, fm_policy_path: str | None, **extra: Any) -> dict[str, Any]:
    """The sidecar of a dataset whose latent the FM policy ``fm`` (loaded from ``fm_policy_path``) encoded."""
    meta = {"feature": FM_LATENT, "fm_policy_path": None if fm_policy_path is None else str(fm_policy_path),
            "encoder_hash": encoder_hash(fm), "viz_dim": int(fm.viz_dim), "image_keys": list(fm.image_keys)}
    return {**meta, **extra}


def write_latent_metadata(root: str | Path, meta: dict[str, Any]) -> None:
    """Write the sidecar into the dataset at ``root``."""
    (Path(root) / LATENT_META_FILE).write_text(json.dumps(meta, indent=2) + "\n")


def read_latent_metadata(root: str | Path) -> dict[str, Any] | None:
    """The sidecar of the dataset at ``root``, None when it has none."""
    path = Path(root) / LATENT_META_FILE
    return json.loads(path.read_text()) if path.is_file() else None


@torch.no_grad()
def encode_frames(fm: nn.Module, preprocessor, frames: dict[str, Tensor]) -> Tensor:
    """FM latent (N, viz_dim) float32 of N raw frames (state (N, Ds), images float (N, C, H, W) in [0, 1]):
    normalized by ``preprocessor`` (the FM's, or FlowMPC's: the same statistics), encoded by the FM policy."""
    obs = preprocessor({k: frames[k] for k in [OBS_STATE, *fm.image_keys]})
    obs = {k: obs[k].unsqueeze(1) for k in [OBS_STATE, *fm.image_keys]}  # (N, 1, ...)
    return fm.encode_observations(obs)[:, 0].float()  # (N, viz_dim)


def check_latent_cache(dataset_meta: Any, fm: nn.Module, policy: str = "flowmpc") -> None:
    """Raise a one-line ValueError when a dataset's cached latent was not made by the encoder of ``fm``."""
    if dataset_meta is None or FM_LATENT not in getattr(dataset_meta, "features", {}):
        return
    fix = ("re-create it with python -m lerobot_flowmpc.datasets.latents --fm_policy_path=<this FM "
           "checkpoint>, or train on the dataset without the cache")
    meta = read_latent_metadata(dataset_meta.root)
    if meta is None:
        raise ValueError(f"{policy}: dataset {dataset_meta.root} has {FM_LATENT} "
                         f"but no {LATENT_META_FILE}: {fix}")
    mine, theirs = encoder_hash(fm), meta.get("encoder_hash")
    if mine != theirs:
        raise ValueError(
            f"{policy}: the {FM_LATENT} of dataset {dataset_meta.root} comes from FM encoder {theirs} "
            f"({meta.get('fm_policy_path')}), but the policy's FM encoder is {mine}: {fix}"
        )
    width = tuple(dataset_meta.features[FM_LATENT]["shape"])
    if width != (int(fm.viz_dim),):
        raise ValueError(f"{policy}: {FM_LATENT} has shape {width}, the FM's viz_dim is {fm.viz_dim}: {fix}")


__all__ = [
    "FM_LATENT",
    "LATENT_META_FILE",
    "check_latent_cache",
    "encode_frames",
    "encoder_hash",
    "latent_metadata",
    "read_latent_metadata",
    "write_latent_metadata",
]
