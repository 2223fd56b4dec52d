"""CPU-scale replication on PickCube-v1: FM alone vs FlowMPC, end and anytime success with 95% Wilson CIs.

The demo pipeline (``lerobot_flowmpc.demo``) at a larger size: more demonstrations and training steps, and
at least 200 evaluation episodes per policy on the same seeds. Prints the results table and the wall/CPU
time of every stage; everything lands in ``--output_dir``. Takes about an hour on a 2-core CPU.

    python benchmarks/bench_fm_vs_flowmpc.py --output_dir outputs/bench_fm_vs_flowmpc
"""

import argparse
from dataclasses import replace
from pathlib import Path

from lerobot_flowmpc.demo import FULL, apply_overrides, run_demo

BENCH = replace(FULL, episodes=100, fm_steps=3000, wm_steps=1000, online_steps=3000, eval_episodes=200)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--output_dir", type=Path, required=True, help="new folder for all outputs")
    p.add_argument("--obs_mode", choices=("state", "rgb"), default="state")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a size field (see lerobot_flowmpc.demo.DemoSize)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--flowmpc_mode", choices=("rerank", "flowmpc"), default="rerank",
                   help="FlowMPC planner for collection and evaluation (see lerobot_flowmpc.demo)")
    args = p.parse_args()
    size = apply_overrides(BENCH, args.overrides)
    if size.eval_episodes < 200:
        raise SystemExit(f"the benchmark needs >= 200 eval episodes per policy, got {size.eval_episodes}")
    run_demo(args.output_dir, size, obs_mode=args.obs_mode, seed=args.seed, quiet=True,
             flowmpc_mode=args.flowmpc_mode)


if __name__ == "__main__":
    main()
