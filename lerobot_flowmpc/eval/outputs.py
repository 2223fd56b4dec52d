"""The files of an evaluation: ``results.json`` (per-episode and aggregated metrics), ``results.md``
(tables), ``comparison.png`` and, with checkpoint curves, ``curves.png`` + ``curves.json``; written to a
temporary folder, then renamed."""

from __future__ import annotations

import json
from pathlib import Path

import draccus

from lerobot_flowmpc.atomic import atomic_dir
from lerobot_flowmpc.eval.metrics import markdown_table, paired_table
from lerobot_flowmpc.eval.plots import plot_comparison, plot_curves
from lerobot_flowmpc.paths import check_new_output_dir


def config_metadata(cfg) -> dict | str:
    """A config as JSON-ready metadata with its ``type`` (its repr when draccus cannot encode it); for
    PickSingleYCB-v1 also the ``object_set`` it runs on (``ycb``, or ``standin``: not YCB)."""
    try:
        meta = {"type": cfg.type, **draccus.encode(cfg)}
    except Exception:  # noqa: BLE001 - metadata only
        return repr(cfg)
    if meta.get("task") == "PickSingleYCB-v1":
        from lerobot_flowmpc.envs.ycb_standin import object_set

        meta["object_set"] = object_set(meta["task"])
    return meta


def _strip(result: dict) -> dict:
    return {k: v for k, v in result.items() if k not in ("episodes", "seeds")}


def write_outputs(
    output_dir: Path, results: dict[str, dict], curves: dict[str, list[dict]] | None, meta: dict,
    baselines: list[str] | None = None,
) -> None:
    """Write results.json/.md and plots into a temp folder, then rename it to ``output_dir``; results.md
    pairs every policy with each of ``baselines`` (default: the first policy)."""
    output_dir = check_new_output_dir(output_dir)
    with atomic_dir(output_dir) as tmp:
        seeds = meta.get("seeds")
        md = [f"Env seeds {seeds[0]}-{seeds[1]} (up to {meta.get('n_episodes')} episodes per policy: see "
              "the episodes column).\n"] if seeds else []
        if isinstance(meta.get("env"), dict) and meta["env"].get("object_set") == "standin":
            md.append("Objects: the generated stand-in set (lerobot_flowmpc.envs.ycb_standin), not YCB.\n")
        if results:
            md.append(markdown_table(results))
            if len(results) > 1:
                md.append("\nPaired on the same seeds (exact two-sided sign test on discordant episodes):\n")
                md.extend(paired_table(results, b) for b in baselines or [next(iter(results))])
            plot_comparison(results, tmp / "comparison.png")
        if curves:
            md.append("\nOver training checkpoints:\n")
            for name, points in curves.items():
                md.append(markdown_table({f"{name} @ {p['step']}": p for p in points}))
            plot_curves(curves, tmp / "curves.png")
            (tmp / "curves.json").write_text(
                json.dumps({n: [_strip(p) for p in pts] for n, pts in curves.items()}, indent=2)
            )
        (tmp / "results.md").write_text("\n".join(md))
        (tmp / "results.json").write_text(json.dumps({"meta": meta, "results": results}, indent=2))
