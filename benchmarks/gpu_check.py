"""One prepared device check: FM training throughput, FM proposal latency and the planner's env-steps/s, for
both world-model variants, written as one JSON and one markdown table.

Needs only torch, LeRobot and this package (no simulator, no network: random weights, random inputs of the
paper's shapes). Sizes: the FM at its defaults (ResNet-18 encoder, 128x128 camera, U-Net 256/512/1024,
horizon 16, 10 Euler steps), the paper's planner (K=512 samples, 24 FM proposals, 6 iterations, 64 elites),
state world model H=1 hidden 512 and latent world model H=3 hidden 384, env batches 1/8/64. Sized for about
8 minutes on one recent CUDA GPU; `--tiny=true` shrinks everything so the test suite runs it on a CPU in
seconds. ``--help`` lists the options (``GpuCheckConfig``).

    python benchmarks/gpu_check.py --output_dir=outputs/gpu_check             # cuda if available
    python benchmarks/gpu_check.py --output_dir=outputs/gpu_check --tiny=true --device=cpu --torch_threads=1
"""

import json
import platform
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_flowmpc.cli_config import parse_cli
from lerobot_flowmpc.compat import reports_errors
from lerobot_flowmpc.paths import check_new_output_dir
from lerobot_flowmpc.policies.flow_matching.configuration_flow_matching import (
    FlowMatchingConfig,
)
from lerobot_flowmpc.policies.flow_matching.modeling_flow_matching import FlowMatchingPolicy
from lerobot_flowmpc.policies.flowmpc.planner import PlannerConfig, plan
from lerobot_flowmpc.policies.flowmpc.world_model import LatentWorldModel, StateWorldModel
from lerobot_flowmpc.timing import plan_flops, timeit

CAM = "observation.images.base_camera"


@dataclass(frozen=True)
class CheckSize:
    """What the check measures and at which sizes."""

    image: int = 128  # camera side in pixels
    state_dim: int = 29  # PickCube rgb-mode observation.state
    action_dim: int = 4  # pd_ee_delta_pos
    fm: tuple = ()  # FlowMatchingConfig overrides (empty: its defaults)
    train_batch: int = 64  # FM training batch
    num_samples: int = 512  # MPPI samples K
    num_fm_samples: int = 24  # FM proposals K_pi
    iterations: int = 6  # MPPI iterations
    num_elites: int = 64  # MPPI elites
    state_hidden: int = 512  # state world model width (H = 1)
    latent_hidden: int = 384  # latent world model width (H = 3)
    latent_dim: int = 128  # latent world model z size
    batches: tuple = (1, 8, 64)  # env batch sizes
    reps: int = 10  # timed repetitions (median)


PAPER = CheckSize()
TINY = CheckSize(
    image=16, fm=(("vision_backbone", "small_conv"), ("small_conv_channels", (4, 4)), ("down_dims", (8, 16)),
                  ("time_embed_dim", 8), ("horizon", 4), ("n_action_steps", 2), ("num_inference_steps", 2),
                  ("spatial_softmax_num_keypoints", 4)),
    train_batch=4, num_samples=16, num_fm_samples=4, iterations=2, num_elites=4, state_hidden=16,
    latent_hidden=16, latent_dim=8, batches=(1, 2), reps=2,
)


@dataclass
class GpuCheckConfig:
    """One device check: FM training, FM proposals and the planner, written as gpu_check.json / .md."""

    # New folder for gpu_check.json / .md; required.
    output_dir: Path | None = None
    # Torch device; None: cuda if available, else cpu.
    device: str | None = None
    # Tiny sizes (the test suite's CPU run).
    tiny: bool = False
    # Timed repetitions per measurement (median); None: the size's own (10 paper, 2 tiny).
    reps: int | None = None
    # Torch CPU threads (0: torch's default).
    torch_threads: int = 0

    @reports_errors
    def __post_init__(self) -> None:
        if self.output_dir is None:
            raise ValueError("no output folder: pass --output_dir=<new folder>")
        if self.reps is not None and self.reps < 1:
            raise ValueError(f"reps={self.reps}: must be >= 1; fix --reps")


def make_fm(size: CheckSize, device: torch.device) -> FlowMatchingPolicy:
    """A randomly initialised FM policy with a camera and the state of `size`."""
    cfg = FlowMatchingConfig(
        device=device.type,
        input_features={OBS_STATE: PolicyFeature(FeatureType.STATE, (size.state_dim,)),
                        CAM: PolicyFeature(FeatureType.VISUAL, (3, size.image, size.image))},
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, (size.action_dim,))},
        push_to_hub=False,
        **dict(size.fm),
    )
    return FlowMatchingPolicy(cfg).to(device)


def observations(fm: FlowMatchingPolicy, size: CheckSize, batch: int, device: torch.device, g) -> dict:
    """Normalized observations of `batch` envs: state (B, T, Ds), camera (B, T, 3, S, S)."""
    t = fm.config.n_obs_steps
    return {OBS_STATE: torch.rand(batch, t, size.state_dim, generator=g, device=device) * 2 - 1,
            CAM: torch.randn(batch, t, 3, size.image, size.image, generator=g, device=device)}


def fm_training(fm: FlowMatchingPolicy, size: CheckSize, device: torch.device, g) -> dict:
    """FM updates/s and samples/s (forward + backward + Adam) on a batch of `size.train_batch`."""
    batch = observations(fm, size, size.train_batch, device, g)
    shape = (size.train_batch, fm.config.horizon, size.action_dim)
    batch[ACTION] = torch.rand(shape, generator=g, device=device)  # (B, horizon, A)
    opt = torch.optim.Adam(fm.parameters(), lr=1e-4)
    fm.train()

    def step():
        loss, _ = fm.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()

    seconds = timeit(step, device, size.reps)
    fm.eval()
    return {"batch": size.train_batch, "updates_per_s": 1 / seconds,
            "samples_per_s": size.train_batch / seconds}


def world_model(variant: str, x_dim: int, size: CheckSize, device: torch.device):
    """The state (H=1) or latent (H=3) world model at the paper's widths, and its horizon."""
    if variant == "state":
        return StateWorldModel(x_dim, size.action_dim, hidden_dim=size.state_hidden, num_layers=2, num_q=5,
                               gamma=0.95, tau=0.01, rho=0.5).to(device).eval(), 1
    return LatentWorldModel(x_dim, size.action_dim, hidden_dim=size.latent_hidden, num_layers=2, num_q=5,
                            latent_dim=size.latent_dim, gamma=0.95, tau=0.01, rho=0.5).to(device).eval(), 3


@torch.no_grad()
def planning_rows(fm: FlowMatchingPolicy, size: CheckSize, device: torch.device, g) -> list[dict]:
    """Per env batch: FM proposal latency, and per world model the planning call and the full FlowMPC step."""
    rows = []
    k_pi = size.num_fm_samples
    for b in size.batches:
        obs = observations(fm, size, b, device, g)
        last = {k: v[:, -1:] for k, v in obs.items()}  # (B, 1, ...): the frame a step encodes
        z_viz = fm.encode_observations(obs)  # (B, T, viz)
        t_enc = timeit(lambda last=last: fm.encode_observations(last), device, size.reps)
        t_props = timeit(lambda obs=obs, z=z_viz: fm.sample_action_chunks(obs, k_pi, generator=g, z_viz=z),
                         device, size.reps)
        props = fm.sample_action_chunks(obs, k_pi, generator=g, z_viz=z_viz)  # (B, K_pi, Hf, A)
        x = torch.cat([obs[OBS_STATE][:, -1], z_viz[:, -1]], dim=-1)  # (B, Dx)
        for variant in ("state", "latent"):
            wm, horizon = world_model(variant, x.shape[-1], size, device)
            cfg = PlannerConfig(horizon=horizon, num_samples=size.num_samples, iterations=size.iterations,
                                num_elites=size.num_elites)
            t_plan = timeit(lambda wm=wm, cfg=cfg, x=x, props=props: plan(wm, x, props, None, cfg, g),
                            device, size.reps)
            step = t_enc + t_props + t_plan
            rows.append({"envs": b, "world_model": variant, "H": horizon, "encode_ms": 1e3 * t_enc,
                         "fm_proposals_ms": 1e3 * t_props, "plan_ms": 1e3 * t_plan, "step_ms": 1e3 * step,
                         "env_steps_per_s": b / step, "plan_gflop_per_env_step": plan_flops(wm, cfg) / 1e9})
    return rows


def markdown(result: dict) -> str:
    """The check as markdown: the machine, FM training, and the planning table."""
    tr = result["fm_training"]
    lines = [
        f"Device check on {result['device_name']} ({result['device']}), torch {result['torch']}, "
        f"{result['size_name']} sizes; {result['seconds']:.0f} s.",
        "",
        f"FM training (batch {tr['batch']}): {tr['updates_per_s']:.2f} updates/s, "
        f"{tr['samples_per_s']:.1f} samples/s.",
        "",
        "| envs | world model | H | encode ms | FM proposals ms | plan ms | FlowMPC step ms | env-steps/s |",
        "| ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    lines += [f"| {r['envs']} | {r['world_model']} | {r['H']} | {r['encode_ms']:.2f} | "
              f"{r['fm_proposals_ms']:.2f} | {r['plan_ms']:.2f} | {r['step_ms']:.2f} | "
              f"{r['env_steps_per_s']:.1f} |" for r in result["planning"]]
    return "\n".join(lines) + "\n"


def run_check(size: CheckSize, device: torch.device, size_name: str) -> dict:
    """Measure everything of `size` on `device`; the JSON-ready result."""
    t0 = time.perf_counter()
    torch.manual_seed(0)
    g = torch.Generator(device=device).manual_seed(0)
    fm = make_fm(size, device)
    result = {
        "device": str(device),
        "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor()
        or platform.machine(),
        "torch": torch.__version__,
        "size_name": size_name,
        "size": asdict(size),
        "fm_training": fm_training(fm, size, device, g),
        "planning": planning_rows(fm, size, device, g),
    }
    result["seconds"] = time.perf_counter() - t0
    return result


def main(argv: list[str] | None = None) -> dict:
    args = parse_cli(GpuCheckConfig, argv)
    if args.torch_threads:
        torch.set_num_threads(args.torch_threads)
    out = check_new_output_dir(args.output_dir)
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    size = TINY if args.tiny else PAPER
    if args.reps is not None:
        size = replace(size, reps=args.reps)
    result = run_check(size, device, "tiny" if args.tiny else "paper")
    out.mkdir(parents=True, exist_ok=True)
    (out / "gpu_check.json").write_text(json.dumps(result, indent=2) + "\n")
    (out / "gpu_check.md").write_text(markdown(result))
    print(markdown(result))
    return result


if __name__ == "__main__":
    main()
