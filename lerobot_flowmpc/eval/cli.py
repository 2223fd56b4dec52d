"""``flowmpc-eval``: evaluate LeRobot policy checkpoints with the paper's metrics.

Examples::

    flowmpc-eval --env.type=maniskill --env.task=PickCube-v1 --n_episodes=100 \\
        --policy.path=outputs/fm/checkpoints/last/pretrained_model --label=fm \\
        --policy.path=outputs/flowmpc/checkpoints/last/pretrained_model --label=flowmpc \\
        --modes=flowmpc,mppi,fm_only --output_dir=outputs/eval/cmp

    flowmpc-eval --env.type=maniskill --train_dir=outputs/fm --n_episodes=20   # curves over checkpoints

    flowmpc-eval --config_path=configs/eval_pickcube_cpu.json --policy.path=... --label=...   # JSON preset

Every variant runs on the same env seeds ``seed, seed + 1, ...`` (``rollouts``). Outputs in
``--output_dir`` (``outputs``): ``results.json``, ``results.md``, ``comparison.png`` and, with
``--train_dir``, ``curves.png`` + ``curves.json``.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import PRETRAINED_MODEL_DIR
from lerobot.utils.import_utils import register_third_party_plugins

from lerobot_flowmpc.eval.config_file import CONFIG_KEYS, expand_config_path
from lerobot_flowmpc.eval.metrics import markdown_table
from lerobot_flowmpc.eval.outputs import config_metadata, write_outputs
from lerobot_flowmpc.eval.rollouts import (
    Variant,
    check_variants,
    evaluate_variants,
    find_checkpoints,
    parse_env_config,
)
from lerobot_flowmpc.paths import check_new_output_dir
from lerobot_flowmpc.policies.flowmpc.configuration_flowmpc import MODES as PLANNER_MODES


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="flowmpc-eval",
        description="Evaluate LeRobot policy checkpoints with anytime/end success and 95% Wilson CIs. "
        "Unrecognised --env.<field>=... arguments configure the env (default --env.type=maniskill); "
        "--policy.<field>=... arguments override every checkpoint's config.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,  # every option's line shows its default
    )
    p.add_argument("--config_path", default=None,
                   help="JSON file with these settings (keys: " + ", ".join(CONFIG_KEYS) + "); "
                   "flags given beside it override it (see configs/README.md) (default: none)%(default).0s")
    p.add_argument("--policy.path", dest="paths", action="append", default=[],
                   help="checkpoint (pretrained_model dir or Hub id); repeat to compare several (default: "
                   "none)%(default).0s")
    p.add_argument("--label", dest="labels", action="append", default=[],
                   help="name of the matching --policy.path in tables (default: derived from the path)"
                   "%(default).0s")  # %(default).0s prints nothing: the default is said in words
    p.add_argument("--modes", default="",
                   help=f"comma list of FlowMPC planner modes {PLANNER_MODES}: each flowmpc checkpoint is "
                   "evaluated once per mode (--policy.mode=<mode>) (default: none, the checkpoint's own mode)"
                   "%(default).0s")
    p.add_argument("--train_dir", action="append", default=[],
                   help="lerobot-train output dir: evaluate every checkpoints/<step> and draw curves.png "
                   "(default: none)%(default).0s")
    p.add_argument("--n_episodes", type=int, default=50, help="episodes per checkpoint")
    p.add_argument("--batch_size", type=int, default=1, help="parallel envs per rollout")
    p.add_argument("--seed", type=int, default=100_000,
                   help="first env seed (episode i uses seed + i); the default keeps evaluation disjoint "
                   "from demonstration (0+) and online collection (1000+ / 10000+) seeds")
    p.add_argument("--device", default=None, help="policy device (default: the checkpoint's)%(default).0s")
    p.add_argument("--output_dir", type=Path, default=None, help="where results go, a new or empty folder "
                   "(default: outputs/eval/<date>/<time>_flowmpc_eval)%(default).0s")
    return p


def _default_label(path: str) -> str:
    parts = Path(path).parts
    if len(parts) >= 3 and parts[-1] == PRETRAINED_MODEL_DIR:
        return f"{parts[-4] if len(parts) >= 4 else parts[-3]}@{parts[-2]}"
    return Path(path).name or path


def build_variants(
    paths: list[str], labels: list[str], modes: list[str], overrides: list[str]
) -> list[Variant]:
    """One variant per checkpoint, or per (flowmpc checkpoint, planner mode) when ``modes`` is given."""
    if labels and len(labels) != len(paths):
        raise SystemExit(
            f"got {len(labels)} --label for {len(paths)} --policy.path: give one per path or none"
        )
    bad = [m for m in modes if m not in PLANNER_MODES]
    if bad:
        raise SystemExit(f"unknown planner mode(s) {bad}: choose from {PLANNER_MODES}")
    variants = []
    for i, path in enumerate(paths):
        label = labels[i] if labels else _default_label(path)
        ptype = None
        try:
            ptype = PreTrainedConfig.from_pretrained(path).type
        except Exception:  # noqa: BLE001 - reported properly when the variant is loaded
            pass
        if modes and ptype == "flowmpc":
            variants += [Variant(f"{label}:{m}", path, [*overrides, f"--mode={m}"]) for m in modes]
        else:
            if modes:
                print(f"note: {label} is a {ptype} checkpoint, not flowmpc: evaluated once, without --modes")
            variants.append(Variant(label, path, list(overrides)))
    return variants


def parse_args(argv: list[str] | None = None) -> tuple[argparse.Namespace, EnvConfig, list[str]]:
    """Command line (``--config_path`` expanded) -> (flags, env config, ``--<field>`` policy overrides)."""
    argv = expand_config_path(list(sys.argv[1:] if argv is None else argv))
    args, rest = build_parser().parse_known_args(argv)
    env_args = [a for a in rest if a.startswith("--env.")]
    policy_overrides = ["--" + a[len("--policy."):] for a in rest if a.startswith("--policy.")]
    unknown = [a for a in rest if a not in env_args and not a.startswith("--policy.")]
    if unknown:
        raise SystemExit(f"unrecognised arguments {unknown}: see flowmpc-eval --help")
    if args.n_episodes < 1:
        raise SystemExit(f"--n_episodes must be >= 1, got {args.n_episodes}")
    return args, parse_env_config(env_args), policy_overrides


def main(argv: list[str] | None = None) -> dict:
    logging.basicConfig(level=logging.WARNING)
    register_third_party_plugins()
    args, env_cfg, policy_overrides = parse_args(argv)
    if not args.paths and not args.train_dir:
        raise SystemExit("nothing to evaluate: pass --policy.path=<checkpoint> (repeatable) or --train_dir")
    modes = [m for m in args.modes.split(",") if m]
    output_dir = args.output_dir or Path("outputs/eval") / time.strftime("%Y-%m-%d/%H-%M-%S_flowmpc_eval")
    check_new_output_dir(output_dir)  # before the episodes: a folder that cannot be written loses nothing

    common = dict(env_cfg=env_cfg, n_episodes=args.n_episodes, batch_size=args.batch_size,
                  start_seed=args.seed, device=args.device)
    variants = build_variants(args.paths, args.labels, modes, policy_overrides)
    runs = {}  # train dir name -> (checkpoints, their variants)
    for train_dir in args.train_dir:
        ckpts = find_checkpoints(Path(train_dir))
        runs[Path(train_dir).name] = ckpts, [
            Variant(f"{Path(train_dir).name}@{step}", str(p), list(policy_overrides)) for step, p in ckpts
        ]
    check_variants(variants + [v for _, vs in runs.values() for v in vs], env_cfg)  # before any episode
    results = evaluate_variants(variants, **common) if variants else {}
    curves: dict[str, list[dict]] = {}
    for name, (ckpts, ckpt_variants) in runs.items():
        res = evaluate_variants(ckpt_variants, desc=f"checkpoints of {name}", **common)
        pairs = zip(ckpts, ckpt_variants, strict=True)
        curves[name] = [{"step": step, **res[v.label]} for (step, _), v in pairs]
    meta = {
        "env": config_metadata(env_cfg),
        "n_episodes": args.n_episodes,
        "seeds": [args.seed, args.seed + args.n_episodes - 1],
        "confidence": 0.95,
        "interval": "wilson",
        "argv": list(argv) if argv is not None else sys.argv[1:],
    }
    write_outputs(output_dir, results, curves, meta)
    if results:
        print(markdown_table(results))
    print(f"results written to {output_dir}")
    return {"results": results, "curves": curves, "output_dir": str(output_dir)}


def cli() -> None:
    main()


if __name__ == "__main__":
    cli()
