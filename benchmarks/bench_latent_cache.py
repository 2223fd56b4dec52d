"""World-model updates/s of FlowMPC with images (the frozen FM encoder runs on every batch) vs with the cached
FM latent (``python -m lerobot_flowmpc.datasets.latents``), on a toy RGB dataset made here.

Each update is what ``lerobot-train`` does per step: a DataLoader batch of the dataset (video decoded when
it has images), the FlowMPC preprocessor, ``policy.forward``, backward and an Adam step; the same seed,
batch size and world model for both. Run: ``python benchmarks/bench_latent_cache.py [--updates=40]``
(``--help`` lists the options, ``LatentCacheBenchConfig``).
"""

import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the toy dataset / FM builders
from conftest import IMG, save_fm_checkpoint, write_dataset  # noqa: E402

from lerobot_flowmpc.cli_config import parse_cli  # noqa: E402
from lerobot_flowmpc.datasets.latents import cache_fm_latents  # noqa: E402
from lerobot_flowmpc.policies.flowmpc.configuration_flowmpc import FlowMPCConfig  # noqa: E402
from lerobot_flowmpc.policies.flowmpc.modeling_flowmpc import FlowMPCPolicy  # noqa: E402
from lerobot_flowmpc.policies.flowmpc.processor_flowmpc import make_flowmpc_pre_post_processors  # noqa: E402

STATE_DIM = 7


@dataclass
class LatentCacheBenchConfig:
    """World-model updates/s with images vs with the cached FM latent, on a toy RGB dataset."""

    # Episodes of the toy dataset.
    n_episodes: int = 6
    # Frames per episode of the toy dataset.
    episode_length: int = 50
    # World-model batch size.
    batch_size: int = 64
    # Timed updates per training data.
    updates: int = 40
    # Untimed updates first.
    warmup: int = 3
    # DataLoader workers.
    num_workers: int = 0
    # FlowMPC world model (FlowMPCConfig.world_model).
    world_model: str = "latent"
    # World-model horizon H.
    horizon: int = 3
    # Torch device.
    device: str = "cpu"
    # FM encoder: small_conv or resnet18 (the paper's).
    vision_backbone: str = "small_conv"


def updates_per_s(dataset, fm_dir: Path, args) -> tuple[float, float, float]:
    """World-model updates/s on ``dataset``, and the ms per update spent loading the batch and in the update
    (preprocessor, forward, backward, step); the first ``args.warmup`` updates are not timed."""
    torch.manual_seed(0)
    cfg = FlowMPCConfig(fm_policy_path=str(fm_dir), device=args.device, world_model=args.world_model,
                        horizon=args.horizon, hidden_dim=256, push_to_hub=False)
    policy = FlowMPCPolicy(cfg, dataset_meta=dataset.meta).to(args.device).train()
    pre, _ = make_flowmpc_pre_post_processors(cfg)
    ds = LeRobotDataset(dataset.repo_id, root=dataset.root,
                        delta_timestamps=resolve_delta_timestamps(cfg, dataset.meta))
    loader = torch.utils.data.DataLoader(ds, batch_size=args.batch_size, shuffle=True, drop_last=True,
                                         num_workers=args.num_workers,
                                         generator=torch.Generator().manual_seed(0))
    opt = torch.optim.Adam(policy.get_optim_params(), lr=3e-4)
    done, t0, it, load_s, step_s = 0, None, iter(loader), 0.0, 0.0
    while done < args.warmup + args.updates:
        t_load = time.perf_counter()
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            continue
        t_step = time.perf_counter()
        loss, _ = policy.forward(pre(batch))
        opt.zero_grad()
        loss.backward()
        opt.step()
        policy.update()
        done += 1
        if done > args.warmup:
            load_s, step_s = load_s + t_step - t_load, step_s + time.perf_counter() - t_step
        if done == args.warmup:
            t0 = time.perf_counter()
    return args.updates / (time.perf_counter() - t0), 1e3 * load_s / args.updates, 1e3 * step_s / args.updates


def main(argv: list[str] | None = None) -> None:
    args = parse_cli(LatentCacheBenchConfig, argv)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        src = write_dataset(tmp / "rgb", STATE_DIM, with_camera=True, n_episodes=args.n_episodes,
                            episode_len=args.episode_length)
        fm_kw = {} if args.vision_backbone == "small_conv" else {"vision_backbone": args.vision_backbone,
                                                                 "pretrained_backbone_weights": None}
        fm_dir = save_fm_checkpoint(tmp / "fm", dataset=src, **fm_kw)
        t = time.perf_counter()
        cached = cache_fm_latents(src, str(fm_dir), tmp / "cached", drop_images=True, device=args.device)
        cache_s = time.perf_counter() - t
        rows = [("images (encoder every batch)", updates_per_s(src, fm_dir, args)),
                ("cached latent (no video read)", updates_per_s(cached, fm_dir, args))]
    print(f"\n{src.num_frames} frames of {IMG}x{IMG} RGB, FM encoder {args.vision_backbone}, world model "
          f"{args.world_model} H={args.horizon}, batch {args.batch_size}, {args.updates} timed updates, "
          f"device {args.device}, torch threads {torch.get_num_threads()}; caching took {cache_s:.1f} s\n")
    print(f"| {'training data':<30} | {'updates/s':>9} | {'speed-up':>8} | {'load ms':>7} | "
          f"{'update ms':>9} |")
    print(f"|{'-' * 32}|{'-' * 11}|{'-' * 10}|{'-' * 9}|{'-' * 11}|")
    for name, (ups, load_ms, step_ms) in rows:
        print(f"| {name:<30} | {ups:>9.2f} | {ups / rows[0][1][0]:>7.2f}x | {load_ms:>7.1f} | "
              f"{step_ms:>9.1f} |")


if __name__ == "__main__":
    main()
