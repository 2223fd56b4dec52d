"""Cache the frozen FM policy's visual latent of every frame of a LeRobotDataset (paper, stage 4).

Writes a NEW LeRobotDataset: the input one plus the float32 feature ``observation.fm_latent`` (viz_dim,),
optionally without its camera columns (``--drop_images=true``: training then decodes no video), and the
sidecar ``meta/fm_latent.json`` naming the FM checkpoint and the hash of its encoder. Frames are normalized
by the FM checkpoint's own preprocessor and encoded in eval mode (center crop), in batches. ``lerobot-train
--policy.type=flowmpc`` and ``flowmpc-train-online`` on the new dataset then use the latent instead of
re-encoding images (a FlowMPC policy whose FM encoder has another hash refuses the dataset). Example::

    python -m lerobot_flowmpc.datasets.latents --dataset.root=outputs/datasets/pickcube_rgb \\
        --fm_policy_path=outputs/fm/checkpoints/last/pretrained_model \\
        --output_root=outputs/datasets/pickcube_rgb_latent --drop_images=true
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from lerobot_flowmpc.atomic import atomic_dir
from lerobot_flowmpc.cli_config import parse_cli
from lerobot_flowmpc.policies.flowmpc.latent_cache import (
    FM_LATENT,
    encode_frames,
    latent_metadata,
    write_latent_metadata,
)


@dataclass
class SourceDatasetConfig:
    """The dataset whose frames get encoded."""

    # Folder of the LeRobotDataset (null: $HF_LEROBOT_HOME/<repo_id> or the Hub).
    root: str | None = None
    # Its repo id (a local folder needs none).
    repo_id: str | None = None


@dataclass
class LatentCacheConfig:
    """Write a copy of a LeRobotDataset with the frozen FM encoder's latent of every frame."""

    # The dataset to encode.
    dataset: SourceDatasetConfig = field(default_factory=SourceDatasetConfig)
    # The flow_matching checkpoint ('pretrained_model' folder) whose visual encoder FlowMPC embeds; required.
    fm_policy_path: str | None = None
    # Folder of the new dataset (must not exist); required.
    output_root: str | None = None
    # Repo id of the new dataset (null: the input's + '_fm_latent').
    output_repo_id: str | None = None
    # Leave the camera columns out of the new dataset (training reads no video; evaluation still uses the
    # env's).
    drop_images: bool = False
    # Frames encoded per forward pass.
    batch_size: int = 256
    # DataLoader workers decoding frames (0: in this process).
    num_workers: int = 0
    # Device of the encoder (cpu, cuda, ...).
    device: str = "cpu"

    def validate(self) -> None:
        """Raise ValueError naming the flag of the first bad value."""
        if not self.fm_policy_path:
            raise ValueError("--fm_policy_path is required: the flow_matching checkpoint FlowMPC embeds")
        if not self.output_root:
            raise ValueError("--output_root is required: the folder of the new dataset")
        if not self.dataset.root and not self.dataset.repo_id:
            raise ValueError("pass --dataset.root=<LeRobotDataset folder> (or --dataset.repo_id)")
        if self.batch_size < 1 or self.num_workers < 0:
            raise ValueError(f"need --batch_size >= 1 and --num_workers >= 0, "
                             f"got {self.batch_size}, {self.num_workers}")


def load_frozen_fm(fm_policy_path: str, device: str = "cpu"):
    """The FM policy (eval mode, no gradients) and its saved preprocessor, as FlowMPC embeds them."""
    from lerobot.processor import PolicyProcessorPipeline
    from lerobot.utils.constants import POLICY_PREPROCESSOR_DEFAULT_NAME

    from lerobot_flowmpc.policies.flow_matching.modeling_flow_matching import FlowMatchingPolicy
    from lerobot_flowmpc.policies.flowmpc.configuration_flowmpc import (
        fm_config_from_dict,
        load_fm_config_dict,
    )

    cfg = fm_config_from_dict(load_fm_config_dict(fm_policy_path), device=device)
    fm = (FlowMatchingPolicy.from_pretrained(fm_policy_path, config=cfg).to(device).eval()
          .requires_grad_(False))
    pre = PolicyProcessorPipeline.from_pretrained(
        fm_policy_path, config_filename=f"{POLICY_PREPROCESSOR_DEFAULT_NAME}.json",
        overrides={"device_processor": {"device": device}},
    )
    return fm, pre


def dataset_latents(dataset, fm, preprocessor, batch_size: int = 256, num_workers: int = 0) -> np.ndarray:
    """FM latent of every frame of ``dataset`` in index order: (N, viz_dim) float32."""
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, num_workers=num_workers,
                                         shuffle=False)
    out, seen = [], []
    for batch in tqdm(loader, desc="encoding frames with the FM encoder", unit="batch"):
        out.append(encode_frames(fm, preprocessor, batch).cpu().numpy())
        seen.append(batch["index"].reshape(-1).numpy())
    index = np.concatenate(seen)
    if not np.array_equal(index, np.arange(index[0], index[0] + len(index))):
        raise ValueError(f"dataset {dataset.root} returned frames out of index order; re-create it")
    return np.concatenate(out).astype(np.float32)


def cache_fm_latents(
    dataset,
    fm_policy_path: str,
    output_root: str | Path,
    repo_id: str | None = None,
    drop_images: bool = False,
    batch_size: int = 256,
    num_workers: int = 0,
    device: str = "cpu",
):
    """Write ``dataset`` + ``observation.fm_latent`` (minus its cameras with ``drop_images``) to
    ``output_root`` with LeRobot's ``modify_features``; returns the new LeRobotDataset."""
    from lerobot.datasets.compute_stats import get_feature_stats
    from lerobot.datasets.dataset_tools import modify_features
    from lerobot.datasets.io_utils import write_stats
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    output_root = Path(output_root)
    if output_root.exists():
        raise ValueError(f"--output_root={output_root} exists: pass a new folder for the cached dataset")
    if FM_LATENT in dataset.meta.features:
        raise ValueError(f"dataset {dataset.root} already has {FM_LATENT}: "
                         "pass the dataset without the cache")
    fm, pre = load_frozen_fm(fm_policy_path, device)
    missing = [k for k in fm.image_keys if k not in dataset.meta.features]
    if not fm.image_keys or missing:
        raise ValueError(
            f"the FM policy at {fm_policy_path} encodes cameras {fm.image_keys}, "
            f"dataset {dataset.root} lacks "
            f"{missing or 'nothing: a state-only FM has no visual latent'}; "
            "pass an RGB FM policy and its dataset"
        )
    latents = dataset_latents(dataset, fm, pre, batch_size, num_workers)  # (N, viz_dim)
    repo_id = repo_id or f"{dataset.repo_id}_fm_latent"
    info = {"dtype": "float32", "shape": [int(fm.viz_dim)], "names": None}
    dropped = list(fm.image_keys) if drop_images else []
    with atomic_dir(output_root, create=False) as tmp:  # nothing at output_root unless every step succeeds
        modify_features(dataset, add_features={FM_LATENT: (latents, info)}, remove_features=dropped or None,
                        output_dir=tmp, repo_id=repo_id)
        stats = json.loads((tmp / "meta/stats.json").read_text())
        stats[FM_LATENT] = get_feature_stats(latents, axis=0, keepdims=False)
        write_stats(stats, tmp)
        for src in sorted((Path(dataset.root) / "meta").glob("*.json")):  # sidecars (env metadata, ...)
            if not (tmp / "meta" / src.name).exists():
                shutil.copy(src, tmp / "meta" / src.name)
        write_latent_metadata(tmp, latent_metadata(fm, fm_policy_path, images_dropped=bool(drop_images),
                                                   source_dataset=str(dataset.root)))
    return LeRobotDataset(repo_id, root=output_root)


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` (default: the command line), write the cached dataset, print a summary line."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    cfg = parse_cli(LatentCacheConfig, argv)
    try:
        cfg.validate()
        root = cfg.dataset.root
        if root is not None and not (Path(root) / "meta" / "info.json").is_file():
            raise ValueError(f"--dataset.root={root} holds no LeRobotDataset (no meta/info.json)")
        src = LeRobotDataset(cfg.dataset.repo_id or f"local/{Path(root).name}", root=root)
        new = cache_fm_latents(src, cfg.fm_policy_path, cfg.output_root, cfg.output_repo_id, cfg.drop_images,
                               cfg.batch_size, cfg.num_workers, cfg.device)
    except (ValueError, FileExistsError) as err:
        raise SystemExit(f"error: {err}") from None
    print(f"wrote {new.num_frames} frames with {FM_LATENT} {new.meta.features[FM_LATENT]['shape']} "
          f"to {new.root}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
