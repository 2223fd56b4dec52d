"""Evaluate a trained SAC expert: success_once / success_at_end over N seeds with 95% Wilson intervals.

    python benchmarks/bench_sac_expert.py --checkpoint outputs/sac_pickcube --episodes 100

Episodes ignore terminations (ManiSkill's evaluation convention) and run the full time limit with the
expert's deterministic mean action. Seeds are seed_start .. seed_start + episodes - 1. With --curve, also
prints the training curve recorded in the run folder's metrics.jsonl.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from lerobot_flowmpc.eval.metrics import wilson_interval
from lerobot_flowmpc.experts.sac import SACExpert, evaluate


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True, help="run folder or checkpoint folder")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed_start", type=int, default=0)
    parser.add_argument("--num_envs", type=int, default=1, help="parallel envs (CPU: separate instances)")
    parser.add_argument("--sim_backend", default="cpu", choices=["cpu", "gpu"])
    parser.add_argument("--curve", action="store_true", help="also print the run's training curve")
    args = parser.parse_args()
    if args.episodes < 1:
        raise SystemExit(f"--episodes must be >= 1, got {args.episodes}")
    torch.set_num_threads(1)
    try:
        expert = SACExpert.load(args.checkpoint)
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(f"bench_sac_expert: {e}") from None
    seeds = list(range(args.seed_start, args.seed_start + args.episodes))
    t0 = time.perf_counter()
    res = evaluate(expert.act, expert.env_id, expert.control_mode, seeds, num_envs=args.num_envs,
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
