"""Evaluate a trained SAC expert: success_once / success_at_end over N seeds with 95% Wilson intervals.

    python benchmarks/bench_sac_expert.py --checkpoint=outputs/sac_pickcube --n_episodes=100

Episodes ignore terminations (ManiSkill's evaluation convention) and run the full time limit with the
expert's deterministic mean action. Seeds are seed .. seed + n_episodes - 1. With --curve=true,
also prints the training curve recorded in the run folder's metrics.jsonl. ``--help`` lists the options
(``SACExpertBenchConfig``).
"""

import json
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from lerobot_flowmpc.cli_config import parse_cli
from lerobot_flowmpc.compat import reports_errors
from lerobot_flowmpc.eval.metrics import wilson_interval
from lerobot_flowmpc.experts.sac import SACExpert, evaluate_expert

SIM_BACKENDS = ("cpu", "gpu")


@dataclass
class SACExpertBenchConfig:
    """Evaluate a trained SAC expert on consecutive seeds."""

    # Run folder or checkpoint folder of flowmpc-train-sac; required.
    checkpoint: str | None = None
    # Episodes to evaluate (seeds seed .. seed + n_episodes - 1).
    n_episodes: int = 100
    # First env seed.
    seed: int = 0
    # Parallel envs (CPU: separate instances).
    n_envs: int = 1
    # Simulation backend: cpu or gpu.
    sim_backend: str = "cpu"
    # Also print the run's training curve (its metrics.jsonl).
    curve: bool = False

    @reports_errors
    def __post_init__(self) -> None:
        if self.checkpoint is None:
            raise ValueError("no checkpoint: pass --checkpoint=<run or checkpoint folder>")
        if self.n_episodes < 1:
            raise ValueError(f"n_episodes={self.n_episodes}: must be >= 1; fix --n_episodes")
        if self.sim_backend not in SIM_BACKENDS:
            raise ValueError(f"sim_backend={self.sim_backend!r}: choose one of {SIM_BACKENDS}; "
                             "fix --sim_backend")


def print_curve(run_dir: Path) -> None:
    path = run_dir / "metrics.jsonl"
    if not path.is_file():
        print(f"(no {path.name} in {run_dir}; no training curve)")
        return
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    rows = [r for r in rows if r.get("type") == "eval"]
    print(f"\nTraining curve ({rows[0]['episodes'] if rows else 0} eval episodes per point, "
          "deterministic policy)")
    print(f"{'env steps':>10} {'train s':>8} {'success_once':>13} {'success_at_end':>15} {'return':>8}")
    for r in rows:
        print(f"{r['env_steps']:>10} {r['train_seconds']:>8.0f} {r['success_once']:>13.2f} "
              f"{r['success_at_end']:>15.2f} {r['return']:>8.2f}")


def main(argv: list[str] | None = None) -> None:
    args = parse_cli(SACExpertBenchConfig, argv)
    torch.set_num_threads(1)
    try:
        expert = SACExpert.load(args.checkpoint)
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(f"bench_sac_expert: {e}") from None
    seeds = list(range(args.seed, args.seed + args.n_episodes))
    t0 = time.perf_counter()
    res = evaluate_expert(expert.act, expert.env_id, expert.control_mode, seeds, num_envs=args.n_envs,
                   sim_backend=args.sim_backend, progress=True)
    dt = time.perf_counter() - t0
    n = len(seeds)
    print(f"\nSAC expert {expert.env_id} ({expert.control_mode}), trained "
          f"{expert.counters.get('env_steps')} env steps; {n} episodes, seeds {seeds[0]}..{seeds[-1]}, "
          f"{dt:.1f}s")
    print(f"{'metric':<16} {'rate':>6} {'95% Wilson CI':>17} {'k/n':>9}")
    for key in ("success_once", "success_at_end"):
        k = int(res[key].sum())
        lo, hi = wilson_interval(k, n)
        print(f"{key:<16} {k / n:>6.3f} {f'[{lo:.3f}, {hi:.3f}]':>17} {f'{k}/{n}':>9}")
    print(f"{'mean return':<16} {res['return'].mean():>6.2f}")
    if args.curve:
        p = Path(args.checkpoint)
        run_dir = p if (p / "metrics.jsonl").is_file() else p.parent.parent
        print_curve(run_dir)


if __name__ == "__main__":
    main()
