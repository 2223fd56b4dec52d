"""Does a camera FM use its camera? Three measurements on demonstration frames, no rollouts.

1. Image reliance: the FM's executed actions (the first ``n_action_steps`` of a sampled chunk, normalized)
   against the demonstrated ones, once with each window's own images and once with every image replaced by
   the batch's mean image. Equal errors mean the actions do not depend on the camera.
2. Latent spread: how much the visual latent z_viz varies across frames (mean per-dimension standard
   deviation; dimensions that are zero on every frame, i.e. dead after the encoder's ReLU).
3. Linear probe: ridge regression from z_viz to the object's and the gripper's position (metres, from
   ``observation.environment_state``, so the probed dataset must be collected with
   ``--env.privileged_state=true``), fitted on the first 75% of its episodes, R^2 on the rest.

Measurements 1-2 run on every ``--datasets`` root (e.g. the training data and demonstrations on other seeds,
to see a generalisation gap); 3 on those that hold the privileged state. Prints one table.

    python benchmarks/camera_fm_probe.py --policy_path=outputs/fm/checkpoints/last/pretrained_model \\
        --datasets='[outputs/datasets/pickcube_rgb, outputs/datasets/pickcube_rgb_val]'
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from lerobot_flowmpc import compat
from lerobot_flowmpc.cli_config import parse_cli

OBJECT_KEY, TCP_KEY = "extra/obj_pose", "extra/tcp_pose"


@dataclass
class ProbeConfig:
    # The camera FM checkpoint (a pretrained_model folder).
    policy_path: str = ""
    # LeRobotDataset roots with the FM's camera and state features.
    datasets: list[str] = field(default_factory=list)
    # Windows sampled per dataset for measurement 1.
    n_windows: int = 256
    # Seed of the window choice and of the FM's noise.
    seed: int = 0

    @compat.reports_errors
    def __post_init__(self) -> None:
        if not self.policy_path or not self.datasets:
            raise ValueError("pass --policy_path=<FM checkpoint> and --datasets='[<root>, ...]'")
        if self.n_windows < 2:
            raise ValueError(f"n_windows={self.n_windows}: needs >= 2 windows; fix --n_windows")


def linear_probe(z: Tensor, y: Tensor, fit: Tensor, ridge: float = 1e-3) -> Tensor:
    """Held-out R^2 per target column of a ridge fit y ~ [z, 1] on the rows where ``fit`` is True.
    z (N, D), y (N, K), fit (N,) bool -> (K,)."""
    x = torch.cat([z, torch.ones(len(z), 1, dtype=z.dtype)], dim=1)  # (N, D + 1)
    a, b = x[fit], y[fit]
    w = torch.linalg.solve(a.T @ a + ridge * torch.eye(x.shape[1], dtype=z.dtype), a.T @ b)  # (D + 1, K)
    test = y[~fit]
    resid = (x[~fit] @ w - test).pow(2).sum(0)
    return 1 - resid / (test - test.mean(0)).pow(2).sum(0)


def latent_spread(z: Tensor) -> tuple[float, int]:
    """(mean per-dimension std across frames, dimensions zero on every frame) of z (N, D)."""
    return z.std(0).mean().item(), int((z == 0).all(0).sum())


def executed_action_errors(policy, batch: dict[str, Tensor], seed: int) -> tuple[float, float]:
    """MSE of the executed actions with the batch's own images, and with all images replaced by their mean;
    ``batch`` is preprocessed (normalized) with windows of n_obs_steps frames and horizon actions."""
    cfg = policy.config
    start, n = cfg.n_obs_steps - 1, cfg.n_action_steps
    target = batch["action"][:, start:start + n]  # (B, n, A)
    mean_images = {k: batch[k].mean(0, keepdim=True).expand_as(batch[k]) for k in cfg.image_features}
    errors = []
    for images in ({}, mean_images):
        chunks = policy.sample_action_chunks({**batch, **images}, num_samples=1,
                                             generator=torch.Generator().manual_seed(seed))  # (B, 1, H, A)
        errors.append((chunks[:, 0, start:start + n] - target).pow(2).mean().item())
    return errors[0], errors[1]


def _windows(root: str, policy, preprocessor, n: int, seed: int) -> dict[str, Tensor]:
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(f"local/{Path(root).name}", root=root)
    deltas = resolve_delta_timestamps(policy.config, meta)
    ds = LeRobotDataset(meta.repo_id, root=root, delta_timestamps=deltas)
    idx = np.random.default_rng(seed).choice(len(ds), min(n, len(ds)), replace=False)
    items = [ds[int(i)] for i in idx]
    return preprocessor({k: torch.stack([it[k] for it in items]) for k, v in items[0].items()
                         if torch.is_tensor(v)})


def _frame_latents(root: str, policy, preprocessor) -> tuple[Tensor, Tensor | None, Tensor]:
    """z_viz (N, D) of every frame, the privileged state (N, D_priv) or None, episode index (N,)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(f"local/{Path(root).name}", root=root)
    env_key = "observation.environment_state"
    keys = ["observation.state", "episode_index"] + ([env_key] if env_key in ds.features else [])
    table = ds.hf_dataset.select_columns(keys).with_format("torch")[:]  # {key: (N, ...)}
    state, env_state = table["observation.state"], table.get(env_key)  # (N, D_s), (N, D_priv) or None
    zs = []
    for start in range(0, len(ds), 100):
        rows = range(start, min(start + 100, len(ds)))
        items = [ds[i] for i in rows]  # each frame read once, whatever the number of cameras
        frames = {k: torch.stack([it[k] for it in items]) for k in policy.config.image_features}
        batch = preprocessor({**frames, "observation.state": state[start:start + len(rows)]})
        zs.append(policy.encode_observations(batch)[:, 0])  # (n, D)
    return torch.cat(zs), env_state, table["episode_index"]


@torch.no_grad()
def main(argv: list[str] | None = None) -> list[dict]:
    from lerobot.policies import make_pre_post_processors

    from lerobot_flowmpc.datasets.env_metadata import read_env_metadata
    from lerobot_flowmpc.envs.maniskill import state_layout
    from lerobot_flowmpc.policies.flow_matching.modeling_flow_matching import FlowMatchingPolicy

    cfg = parse_cli(ProbeConfig, argv)
    policy = FlowMatchingPolicy.from_pretrained(cfg.policy_path).eval()
    preprocessor, _ = make_pre_post_processors(policy.config, pretrained_path=cfg.policy_path)
    if not policy.config.image_features:
        raise SystemExit(f"{cfg.policy_path} has no camera input: nothing to probe")
    rows = []
    for root in cfg.datasets:
        own, mean_img = executed_action_errors(policy, _windows(root, policy, preprocessor, cfg.n_windows,
                                                                cfg.seed), cfg.seed)
        z, env_state, episode = _frame_latents(root, policy, preprocessor)
        spread, dead = latent_spread(z)
        row = {"dataset": root, "mse_own_images": own, "mse_mean_image": mean_img, "latent_std": spread,
               "dead_dims": dead, "latent_dim": z.shape[1]}
        if env_state is not None:
            layout = state_layout(read_env_metadata(root)["env_id"])
            episodes = episode.unique()  # sorted
            fit = torch.isin(episode, episodes[: max(1, int(0.75 * len(episodes)))])
            for name, key in (("object", OBJECT_KEY), ("gripper", TCP_KEY)):
                row[f"r2_{name}"] = linear_probe(z, env_state[:, layout[key]][:, :3], fit).tolist()
        rows.append(row)
    print("| dataset | executed-action MSE, own images | same, mean image | latent std | dead dims | "
          "probe R^2 object xyz | probe R^2 gripper xyz |")
    print("| --- | ---: | ---: | ---: | ---: | --- | --- |")
    for r in rows:
        r2 = [", ".join(f"{v:.2f}" for v in r[k]) if k in r else "n/a" for k in ("r2_object", "r2_gripper")]
        print(f"| {r['dataset']} | {r['mse_own_images']:.4f} | {r['mse_mean_image']:.4f} | "
              f"{r['latent_std']:.4f} | {r['dead_dims']}/{r['latent_dim']} | {r2[0]} | {r2[1]} |")
    return rows


if __name__ == "__main__":
    main()
