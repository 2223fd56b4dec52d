"""CPU-scale replication on PickCube-v1: FM alone vs the paper's planner (FlowMPC), paired on the same seeds.

The demo pipeline (``lerobot_flowmpc.demo``) with a longer online phase (8000 env steps instead of 1500) that
collects with the paper's planner (``--policy.mode=flowmpc`` plus ``PLANNER_FLAGS``) and a success curve
against online env steps (20 episodes on seeds 300000+ every 1000 steps, FM's level as a line), then
evaluated on 400 held-out seeds (100000+):
FM, FlowMPC, FlowMPC in ``rerank`` mode, and the ablations (first ``ablation_episodes`` of the same seeds):
no FM proposals (``mppi``), no online data (the offline checkpoint), no constraint (trust region and gate
off). ``results.md`` has the paired sign tests against FM; ``curve.png`` the online curve.

``--expert=sac`` is the paper's data path: demonstrations from a SAC agent on the privileged state
(``--expert_path``, or trained first with the demo's ``SAC_RECIPE``, 80k env steps) instead of the scripted
expert, then the same FM, world model, online phase and evaluation.

    python benchmarks/bench_fm_vs_flowmpc.py --output_dir outputs/bench_fm_vs_flowmpc
    python benchmarks/bench_fm_vs_flowmpc.py --output_dir outputs/bench_rerank --flowmpc_mode=rerank
    python benchmarks/bench_fm_vs_flowmpc.py --output_dir outputs/bench_sac --expert=sac --no_ablations
"""

import argparse
from dataclasses import replace
from pathlib import Path

from lerobot_flowmpc.demo import FULL, apply_overrides, run_demo

BENCH = replace(FULL, online_steps=8000, online_eval_freq=1000, online_eval_episodes=20, eval_episodes=400,
                ablation_episodes=50)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--output_dir", type=Path, required=True, help="new folder for all outputs")
    p.add_argument("--obs_mode", choices=("state", "rgb"), default="state")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a size field (see lerobot_flowmpc.demo.DemoSize)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--flowmpc_mode", choices=("flowmpc", "rerank"), default="flowmpc",
                   help="FlowMPC planner for collection and evaluation (see lerobot_flowmpc.demo)")
    p.add_argument("--no_ablations", action="store_true", help="evaluate FM and FlowMPC only")
    p.add_argument("--expert", choices=("scripted", "sac"), default="scripted", help="demonstrator")
    p.add_argument("--expert_path", type=Path, default=None,
                   help="trained SAC run folder for --expert=sac (default: train one first)")
    args = p.parse_args()
    size = apply_overrides(BENCH, args.overrides)
    if args.expert_path is not None and args.expert != "sac":
        raise SystemExit("--expert_path is only used with --expert=sac: add --expert=sac or drop it")
    if size.eval_episodes < 200:
        raise SystemExit(f"the benchmark needs >= 200 eval episodes per policy, got {size.eval_episodes}")
    run_demo(args.output_dir, size, obs_mode=args.obs_mode, seed=args.seed, quiet=True,
             flowmpc_mode=args.flowmpc_mode, ablations=not args.no_ablations, expert=args.expert,
             expert_path=args.expert_path)


if __name__ == "__main__":
    main()
