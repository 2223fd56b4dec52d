#!/usr/bin/env python
"""Speed of the flow_matching policy vs LeRobot's `diffusion` policy with the same U-Net and encoder.

Both policies get the same synthetic batch (state + one camera), the same U-Net widths and the same visual
encoder (ResNet via LeRobot's DiffusionRgbEncoder, or the small CNN; with ``--vision_backbone=small_conv``
the diffusion policy's encoder modules are replaced by the same SmallConvRgbEncoder class, which has the
same feature width). Measured:

- training throughput: samples/s of forward + backward + Adam step;
- latency of one action chunk for one observation (FM: Euler steps; diffusion: its scheduler steps);
- latency of a 24-sample proposal batch for one observation (what FlowMPC asks for every env step): the
  observation is encoded once for both policies (diffusion's global conditioning is computed once and
  repeated), so the difference is the sampler.

Diffusion is measured with its default 100 DDPM steps and with DDIM at FM's step count (equal network calls).
Needs `diffusers` for the diffusion rows (``pip install "lerobot[diffusion]"``); without it only FM is shown.

    python benchmarks/bench_flow_matching.py                       # small CPU sizes, about 1-2 min
    python benchmarks/bench_flow_matching.py --down_dims=[256,512,1024] --vision_backbone=resnet18 \\
        --device=cuda

``--help`` lists the options (``FlowMatchingBenchConfig``).
"""

from dataclasses import dataclass, field

import torch

from lerobot.configs import FeatureType, PolicyFeature

from lerobot_flowmpc import compat
from lerobot_flowmpc.cli_config import parse_cli
from lerobot_flowmpc.compat import reports_errors
from lerobot_flowmpc.policies.flow_matching.configuration_flow_matching import FlowMatchingConfig
from lerobot_flowmpc.policies.flow_matching.modeling_flow_matching import FlowMatchingPolicy
from lerobot_flowmpc.policies.flow_matching.rgb_encoder import SmallConvRgbEncoder
from lerobot_flowmpc.timing import timeit

STATE, ACT, CAM = "observation.state", "action", "observation.images.base_camera"


@dataclass
class FlowMatchingBenchConfig:
    """Speed of flow_matching vs LeRobot's diffusion with the same U-Net and encoder, on a synthetic batch."""

    # Torch device.
    device: str = "cpu"
    # Torch CPU threads.
    torch_threads: int = 1
    # PickCube rgb-mode proprioceptive state.
    state_dim: int = 29
    # Action size.
    action_dim: int = 4
    # Square camera size in pixels.
    image_size: int = 64
    # Visual encoder: small_conv or a torchvision resnet name.
    vision_backbone: str = "small_conv"
    # U-Net widths (e.g. --down_dims=[64,128,256]).
    down_dims: list[int] = field(default_factory=lambda: [64, 128, 256])
    # Action chunk length.
    horizon: int = 16
    # Observation frames per sample.
    n_obs_steps: int = 2
    # Training batch size.
    batch_size: int = 64
    # FM Euler steps (and DDIM steps for diffusion).
    fm_steps: int = 10
    # Proposals per observation.
    num_samples: int = 24
    # Timed training steps (median).
    train_iters: int = 8
    # Timed sampling calls (median).
    infer_iters: int = 5
    # Repeats of the slow 100-step DDPM sampling.
    ddpm_iters: int = 2

    @reports_errors
    def __post_init__(self) -> None:
        if not self.down_dims:
            raise ValueError("down_dims=[]: name at least one U-Net width; fix --down_dims")


def parse_args(argv: list[str] | None = None) -> FlowMatchingBenchConfig:
    return parse_cli(FlowMatchingBenchConfig, argv)


def features(args):
    inputs = {
        STATE: PolicyFeature(FeatureType.STATE, (args.state_dim,)),
        CAM: PolicyFeature(FeatureType.VISUAL, (3, args.image_size, args.image_size)),
    }
    return inputs, {ACT: PolicyFeature(FeatureType.ACTION, (args.action_dim,))}


def common_kwargs(args) -> dict:
    inputs, outputs = features(args)
    crop = int(args.image_size * 0.875)
    return dict(
        device=args.device, input_features=inputs, output_features=outputs, n_obs_steps=args.n_obs_steps,
        horizon=args.horizon, n_action_steps=8, down_dims=tuple(args.down_dims), kernel_size=5, n_groups=8,
        use_film_scale_modulation=True, crop_shape=(crop, crop), pretrained_backbone_weights=None,
        use_group_norm=True, spatial_softmax_num_keypoints=32,
        vision_backbone="resnet18" if args.vision_backbone == "small_conv" else args.vision_backbone,
    )


def make_fm(args) -> FlowMatchingPolicy:
    kw = common_kwargs(args) | {"vision_backbone": args.vision_backbone, "num_inference_steps": args.fm_steps,
                                "time_embed_dim": 128}
    return FlowMatchingPolicy(FlowMatchingConfig(**kw)).to(args.device)


def make_diffusion(args, scheduler: str, steps: int | None):
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    kw = common_kwargs(args) | {"diffusion_step_embed_dim": 128, "noise_scheduler_type": scheduler,
                                "num_inference_steps": steps, "do_mask_loss_for_padding": True}
    cfg = DiffusionConfig(**kw)
    policy = DiffusionPolicy(cfg)
    if args.vision_backbone == "small_conv":
        fm_cfg = FlowMatchingConfig(**(common_kwargs(args) | {"vision_backbone": "small_conv"}))
        encoders = [SmallConvRgbEncoder(fm_cfg) for _ in policy.diffusion.rgb_encoder]
        assert encoders[0].feature_dim == policy.diffusion.rgb_encoder[0].feature_dim
        policy.diffusion.rgb_encoder = torch.nn.ModuleList(encoders)
    return policy.to(args.device)


def make_batch(args, g: torch.Generator) -> dict[str, torch.Tensor]:
    b, t, s = args.batch_size, args.n_obs_steps, args.image_size
    batch = {
        STATE: torch.rand(b, t, args.state_dim, generator=g) * 2 - 1,
        CAM: torch.randn(b, t, 3, s, s, generator=g),
        ACT: torch.rand(b, args.horizon, args.action_dim, generator=g) * 2 - 1,
        "action_is_pad": torch.zeros(b, args.horizon, dtype=torch.bool),
    }
    return {k: v.to(args.device) for k, v in batch.items()}


def timed(fn, iters: int, device: str) -> float:
    """Median seconds per call after one warm-up call (``lerobot_flowmpc.timing.timeit``)."""
    return timeit(fn, torch.device(device), iters, warmup=1)


def train_throughput(policy, batch, args) -> float:
    policy.train()
    opt = torch.optim.Adam(policy.parameters(), lr=1e-4)

    def step():
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()

    return args.batch_size / timed(step, args.train_iters, args.device)


def fm_latencies(policy: FlowMatchingPolicy, obs, args) -> tuple[float, float]:
    policy.eval()
    chunk = timed(lambda: policy.sample_action_chunks(obs, 1), args.infer_iters, args.device)
    props = timed(lambda: policy.sample_action_chunks(obs, args.num_samples), args.infer_iters, args.device)
    return chunk, props


@torch.no_grad()
def diffusion_latencies(policy, obs, args, iters: int) -> tuple[float, float]:
    policy.eval()
    model = policy.diffusion
    stacked = dict(obs)
    stacked["observation.images"] = torch.stack([obs[CAM]], dim=-4)  # (1, T, 1, C, H, W)

    def chunk():
        model.generate_actions(stacked)

    def proposals():
        cond = compat.diffusion_global_conditioning(model, stacked)  # (1, G): encode once
        model.conditional_sample(args.num_samples, global_cond=cond.repeat_interleave(args.num_samples, 0))

    return timed(chunk, iters, args.device), timed(proposals, iters, args.device)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    torch.set_num_threads(args.torch_threads)
    g = torch.Generator().manual_seed(0)
    batch = make_batch(args, g)
    obs = {STATE: batch[STATE][:1], CAM: batch[CAM][:1]}
    rows: dict[str, dict[str, float]] = {}

    torch.manual_seed(0)
    fm = make_fm(args)
    n_params = sum(p.numel() for p in fm.parameters())
    chunk, props = fm_latencies(fm, obs, args)
    rows[f"flow_matching (Euler {args.fm_steps})"] = {
        "train": train_throughput(fm, batch, args), "chunk": chunk, "props": props
    }
    try:
        import diffusers  # noqa: F401
    except ImportError:
        print("diffusers is not installed: diffusion rows skipped (pip install 'lerobot[diffusion]').")
    else:
        torch.manual_seed(0)
        ddim = make_diffusion(args, "DDIM", args.fm_steps)
        n_params_diff = sum(p.numel() for p in ddim.parameters())
        train = train_throughput(ddim, batch, args)  # training does not depend on the sampler
        chunk, props = diffusion_latencies(ddim, obs, args, args.infer_iters)
        rows[f"diffusion (DDIM {args.fm_steps})"] = {"train": train, "chunk": chunk, "props": props}
        ddpm = make_diffusion(args, "DDPM", None)
        ddpm.load_state_dict(ddim.state_dict())
        chunk, props = diffusion_latencies(ddpm, obs, args, args.ddpm_iters)
        rows["diffusion (DDPM 100)"] = {"train": train, "chunk": chunk, "props": props}
        print(f"parameters: flow_matching {n_params / 1e6:.2f} M, diffusion {n_params_diff / 1e6:.2f} M")

    print(
        f"device={args.device} threads={args.torch_threads} batch={args.batch_size} image={args.image_size} "
        f"encoder={args.vision_backbone} down_dims={args.down_dims} horizon={args.horizon} "
        f"n_obs_steps={args.n_obs_steps} proposals={args.num_samples}"
    )
    fm_row = next(iter(rows.values()))
    props_col = f"ms / {args.num_samples} props"
    header = (
        f"{'policy':<26}{'train samples/s':>16}{'ms / chunk':>12}{props_col:>16}"
        f"{'train x':>9}{'chunk x':>9}{'props x':>9}"
    )
    print(header)
    print("-" * len(header))
    for name, r in rows.items():
        print(
            f"{name:<26}{r['train']:>16.1f}{r['chunk'] * 1e3:>12.1f}{r['props'] * 1e3:>16.1f}"
            f"{fm_row['train'] / r['train']:>9.2f}{r['chunk'] / fm_row['chunk']:>9.2f}"
            f"{r['props'] / fm_row['props']:>9.2f}"
        )
    print("x columns: flow_matching's speed-up over that row (FM/row for throughput, row/FM for latency).")


if __name__ == "__main__":
    main()
