"""Planning cost of FlowMPC per env step: both world-model variants, H in {1, 3}, env batch in {1, 8, 64}.

Prints one table: ms per planning call (world model + MPPI only), env-steps/s, FLOPs per env step counted from
the layer sizes, achieved GFLOP/s and its fraction of the measured fp32 matmul peak, the FM proposal cost
(K_pi chunks), the full FlowMPC step, and the FM-only acting latency with the ratio FlowMPC / FM-only.

    python benchmarks/bench_planner.py                    # paper sizes (hidden 512 state / 384 latent)
    python benchmarks/bench_planner.py --preset=cpu       # sizes of configs/flowmpc_pickcube_cpu.json
    python benchmarks/bench_planner.py --device=cuda      # same table on a GPU
    python benchmarks/bench_planner.py --batches=[1,8] --horizons=[3]

``--help`` lists the options (``PlannerBenchConfig``).
"""

import json
from dataclasses import dataclass, field
from pathlib import Path

import torch

from lerobot.configs import FeatureType, PolicyFeature

from lerobot_flowmpc.cli_config import parse_cli
from lerobot_flowmpc.compat import reports_errors
from lerobot_flowmpc.policies.flow_matching.configuration_flow_matching import FlowMatchingConfig
from lerobot_flowmpc.policies.flow_matching.modeling_flow_matching import FlowMatchingPolicy
from lerobot_flowmpc.policies.flowmpc.planner import PlannerConfig, plan
from lerobot_flowmpc.policies.flowmpc.world_model import LatentWorldModel, StateWorldModel
from lerobot_flowmpc.timing import matmul_peak, plan_flops, timeit

ROOT = Path(__file__).resolve().parents[1]
PRESETS = ("paper", "cpu")


@dataclass
class PlannerBenchConfig:
    """Planning cost of FlowMPC per env step, one table row per world model, H and env batch."""

    # Sizes: paper (hidden 512 state / 384 latent) or cpu (those of configs/flowmpc_pickcube_cpu.json).
    preset: str = "paper"
    # Torch device.
    device: str = "cpu"
    # Env batch sizes (e.g. --batches=[1,8,64]).
    batches: list[int] = field(default_factory=lambda: [1, 8, 64])
    # World-model horizons H (e.g. --horizons=[1,3]).
    horizons: list[int] = field(default_factory=lambda: [1, 3])
    # PickCube rgb-mode observation.state.
    state_dim: int = 29
    # Square camera size in pixels.
    image_size: int = 64
    # Timed repetitions per measurement (median).
    reps: int = 5
    # Torch threads (0: leave torch's default).
    torch_threads: int = 0
    # Also write the rows here (a JSON file).
    output_json: Path | None = None

    @reports_errors
    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise ValueError(f"preset={self.preset!r}: choose one of {PRESETS}; fix --preset")


def main(argv: list[str] | None = None) -> None:
    args = parse_cli(PlannerBenchConfig, argv)
    if args.torch_threads:
        torch.set_num_threads(args.torch_threads)
    device = torch.device(args.device)
    torch.manual_seed(0)

    planner_kw = dict(num_samples=512, iterations=6, num_elites=64)
    sizes = {"state": dict(hidden_dim=512, num_q=5), "latent": dict(hidden_dim=384, num_q=5, latent_dim=128)}
    k_pi = 24
    if args.preset == "cpu":
        pol = json.loads((ROOT / "configs" / "flowmpc_pickcube_cpu.json").read_text())["policy"]
        planner_kw = {k: pol[k] for k in ("num_samples", "iterations", "num_elites")}
        k_pi = pol["num_fm_samples"]
        base = dict(hidden_dim=pol["hidden_dim"], num_q=pol["num_q"])
        sizes = {"state": base, "latent": dict(base, latent_dim=pol["latent_dim"])}

    # FM policy with a camera (small conv encoder) sized like the CPU FM preset: proposals + FM-only latency.
    fm_cfg = FlowMatchingConfig(
        device=device.type,
        input_features={
            "observation.state": PolicyFeature(FeatureType.STATE, (args.state_dim,)),
            "observation.images.base_camera": PolicyFeature(
                FeatureType.VISUAL, (3, args.image_size, args.image_size)
            ),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
        vision_backbone="small_conv",
        down_dims=(64, 128, 256),
        push_to_hub=False,
    )
    fm = FlowMatchingPolicy(fm_cfg).to(device).eval()
    x_dim, a_dim = args.state_dim + fm.viz_dim, 4
    peak = matmul_peak(device)
    print(
        f"device={device}  torch threads={torch.get_num_threads()}  "
        f"measured fp32 matmul peak={peak:.1f} GFLOP/s"
    )
    print(
        f"x_dim={x_dim} (state {args.state_dim} + z_viz {fm.viz_dim}), action_dim={a_dim}, "
        f"K={planner_kw['num_samples']}"
        f", K_pi={k_pi}, iterations={planner_kw['iterations']}, elites={planner_kw['num_elites']}, "
        f"FM: {fm_cfg.num_inference_steps} Euler steps, horizon {fm_cfg.horizon}, n_action_steps "
        f"{fm_cfg.n_action_steps}"
    )
    header = (
        f"{'variant':<7}{'H':>3}{'envs':>6}{'plan ms':>10}{'env-st/s':>10}{'GFLOP/st':>10}{'GFLOP/s':>9}"
        f"{'%peak':>7}{'FM24 ms':>9}{'FlowMPC ms':>12}{'FM-only ms':>12}{'ratio':>7}"
    )
    print(header)
    print("-" * len(header))
    rows = []
    gen = torch.Generator(device=device).manual_seed(0)
    with torch.no_grad():
        for b in args.batches:
            obs = {
                "observation.state": torch.rand(b, fm_cfg.n_obs_steps, args.state_dim, device=device),
                "observation.images.base_camera": torch.randn(
                    b, fm_cfg.n_obs_steps, 3, args.image_size, args.image_size, device=device
                ),
            }
            z_viz = fm.encode_observations(obs)  # (B, T, viz)
            # (loop values bound as defaults: timeit calls each lambda at once, in this iteration)
            t_enc = timeit(
                lambda obs=obs: fm.encode_observations({k: v[:, -1:] for k, v in obs.items()}), device,
                args.reps,
            )
            t_fm24 = t_enc + timeit(
                lambda obs=obs, z=z_viz: fm.sample_action_chunks(obs, k_pi, generator=gen, z_viz=z), device,
                args.reps,
            )
            # FM alone: one chunk per n_action_steps env steps (its action queue), encoding every step.
            t_chunk = timeit(
                lambda obs=obs, z=z_viz: fm.sample_action_chunks(obs, 1, generator=gen, z_viz=z), device,
                args.reps,
            )
            t_fm_only = t_enc + t_chunk / fm_cfg.n_action_steps
            for variant in ("state", "latent"):
                for h in args.horizons:
                    kw = dict(gamma=0.95, tau=0.01, rho=0.5, **sizes[variant])
                    cls = StateWorldModel if variant == "state" else LatentWorldModel
                    wm = cls(x_dim, a_dim, num_layers=2, **kw).to(device).eval()
                    cfg = PlannerConfig(horizon=h, **planner_kw)
                    x = torch.randn(b, x_dim, device=device)
                    props = (
                        torch.rand(b, k_pi, fm_cfg.horizon, a_dim, device=device) * 2 - 1 if k_pi else None
                    )
                    t_plan = timeit(
                        lambda wm=wm, x=x, props=props, cfg=cfg: plan(wm, x, props, None, cfg, gen), device,
                        args.reps,
                    )
                    flops = plan_flops(wm, cfg)
                    achieved = flops * b / t_plan / 1e9
                    t_total = t_plan + (t_fm24 if k_pi else t_enc)
                    row = dict(
                        variant=variant,
                        H=h,
                        envs=b,
                        plan_ms=1e3 * t_plan,
                        env_steps_per_s=b / t_total,
                        gflop_per_step=flops / 1e9,
                        gflops=achieved,
                        frac_peak=achieved / peak,
                        fm24_ms=1e3 * t_fm24,
                        flowmpc_ms=1e3 * t_total,
                        fm_only_ms=1e3 * t_fm_only,
                        ratio=t_total / t_fm_only,
                    )
                    rows.append(row)
                    print(
                        f"{variant:<7}{h:>3}{b:>6}{row['plan_ms']:>10.1f}{row['env_steps_per_s']:>10.1f}"
                        f"{row['gflop_per_step']:>10.3f}{achieved:>9.1f}{100 * row['frac_peak']:>6.1f}%"
                        f"{row['fm24_ms']:>9.1f}{row['flowmpc_ms']:>12.1f}{row['fm_only_ms']:>12.2f}"
                        f"{row['ratio']:>7.1f}"
                    )
    print(
        "plan ms: world model + MPPI per call (all envs); env-st/s counts the full FlowMPC step "
        "(FM proposals "
        "+ plan); FM-only ms: per env step, encoder every step + one chunk every n_action_steps."
    )
    if args.output_json:
        result = dict(device=str(device), peak_gflops=peak, rows=rows)
        args.output_json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
