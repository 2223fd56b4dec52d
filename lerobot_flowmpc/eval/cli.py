"""``flowmpc-eval``: evaluate LeRobot policy checkpoints with the paper's metrics.

Examples::

    flowmpc-eval --env.type=maniskill --env.task=PickCube-v1 --n_episodes=100 \\
        --policy.path=outputs/fm/checkpoints/last/pretrained_model --label=fm \\
        --policy.path=outputs/flowmpc/checkpoints/last/pretrained_model --label=flowmpc \\
        --modes=flowmpc,mppi,fm_only --output_dir=outputs/eval/cmp

    flowmpc-eval --env.type=maniskill --train_dir=outputs/fm --n_episodes=20   # curves over checkpoints

    flowmpc-eval --config_path=configs/eval_pickcube_cpu.json --policy.path=... --label=...   # a preset

Every option is a field of ``EvalConfig`` (``flowmpc-eval --help`` lists them with their defaults).

Every variant runs on the same env seeds ``seed, seed + 1, ...`` (``rollouts``). Outputs in
``--output_dir`` (``outputs``): ``results.json``, ``results.md``, ``comparison.png`` and, with
``--train_dir``, ``curves.png`` + ``curves.json``.
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

from lerobot.configs.policies import PreTrainedConfig
from lerobot.utils.constants import PRETRAINED_MODEL_DIR
from lerobot.utils.import_utils import register_third_party_plugins

from lerobot_flowmpc.eval.config import EvalConfig, parse_eval_cli
from lerobot_flowmpc.eval.metrics import markdown_table
from lerobot_flowmpc.eval.outputs import config_metadata, write_outputs
from lerobot_flowmpc.eval.rollouts import (
    Variant,
    check_variants,
    evaluate_variants,
    find_checkpoints,
)
from lerobot_flowmpc.paths import check_new_output_dir


def _default_label(path: str) -> str:
    parts = Path(path).parts
    if len(parts) >= 3 and parts[-1] == PRETRAINED_MODEL_DIR:
        return f"{parts[-4] if len(parts) >= 4 else parts[-3]}@{parts[-2]}"
    return Path(path).name or path


def build_variants(cfg: EvalConfig) -> list[Variant]:
    """One variant per checkpoint, or per (flowmpc checkpoint, planner mode) when ``cfg.modes`` is given."""
    overrides = cfg.policy.overrides
    variants = []
    for i, path in enumerate(cfg.policy.path):
        label = cfg.label[i] if cfg.label else _default_label(path)
        ptype = None
        try:
            ptype = PreTrainedConfig.from_pretrained(path).type
        except Exception:  # noqa: BLE001 - reported properly when the variant is loaded
            pass
        if cfg.modes and ptype == "flowmpc":
            variants += [Variant(f"{label}:{m}", path, [*overrides, f"--mode={m}"]) for m in cfg.modes]
        else:
            if cfg.modes:
                print(f"note: {label} is a {ptype} checkpoint, not flowmpc: evaluated once, without --modes")
            variants.append(Variant(label, path, list(overrides)))
    return variants


def main(argv: list[str] | None = None) -> dict:
    logging.basicConfig(level=logging.WARNING)
    register_third_party_plugins()
    cfg = parse_eval_cli(argv)
    if not cfg.policy.path and not cfg.train_dir:
        raise SystemExit("nothing to evaluate: pass --policy.path=<checkpoint> (repeatable) or --train_dir")
    output_dir = cfg.output_dir or Path("outputs/eval") / time.strftime("%Y-%m-%d/%H-%M-%S_flowmpc_eval")
    check_new_output_dir(output_dir)  # before the episodes: a folder that cannot be written loses nothing

    common = dict(env_cfg=cfg.env, n_episodes=cfg.n_episodes, batch_size=cfg.batch_size,
                  start_seed=cfg.seed, device=cfg.device)
    variants = build_variants(cfg)
    runs = {}  # train dir name -> (checkpoints, their variants)
    for train_dir in cfg.train_dir:
        ckpts = find_checkpoints(Path(train_dir))
        runs[Path(train_dir).name] = ckpts, [
            Variant(f"{Path(train_dir).name}@{step}", str(p), list(cfg.policy.overrides)) for step, p in ckpts
        ]
    check_variants(variants + [v for _, vs in runs.values() for v in vs], cfg.env)  # before any episode
    results = evaluate_variants(variants, **common) if variants else {}
    curves: dict[str, list[dict]] = {}
    for name, (ckpts, ckpt_variants) in runs.items():
        res = evaluate_variants(ckpt_variants, desc=f"checkpoints of {name}", **common)
        pairs = zip(ckpts, ckpt_variants, strict=True)
        curves[name] = [{"step": step, **res[v.label]} for (step, _), v in pairs]
    meta = {
        "env": config_metadata(cfg.env),
        "n_episodes": cfg.n_episodes,
        "seeds": [cfg.seed, cfg.seed + cfg.n_episodes - 1],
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
