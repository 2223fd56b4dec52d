"""Success against online env steps (the paper's success curves): ``curve.json`` + ``curve.png``.

``flowmpc-train-online`` appends one point per periodic evaluation and rewrites both files each time (via a
temporary file and a rename, so a kill never leaves a half-written file). The FM policy's level on the
same evaluation seeds is drawn as horizontal lines.
"""

from __future__ import annotations

import json
from pathlib import Path

from lerobot_flowmpc.atomic import atomic_file

CURVE_JSON = "curve.json"
CURVE_PNG = "curve.png"


def write_curve(output_dir: Path, points: list[dict], fm_level: dict | None, meta: dict) -> None:
    """points: ``[{"env_steps", "end", "anytime", "end_ci", "anytime_ci"}]``; fm_level: ``{"end",
    "anytime", ...}`` of the FM alone on the same seeds (or None)."""
    output_dir = Path(output_dir)
    payload = {"meta": meta, "fm": fm_level, "points": points}
    with atomic_file(output_dir / CURVE_JSON) as tmp:
        tmp.write_text(json.dumps(payload, indent=2))
    if points:
        with atomic_file(output_dir / CURVE_PNG) as tmp:
            _plot(points, fm_level, meta, tmp)


def _plot(points: list[dict], fm_level: dict | None, meta: dict, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.0, 3.8))
    steps = [p["env_steps"] for p in points]
    for metric, style in (("end", "-"), ("anytime", "--")):
        line = ax.plot(steps, [100 * p[metric] for p in points], style, marker="o",
                       label=f"{meta.get('label', 'planner')} {metric}")[0]
        ax.fill_between(steps, [100 * p[f"{metric}_ci"][0] for p in points],
                        [100 * p[f"{metric}_ci"][1] for p in points], color=line.get_color(), alpha=0.15)
        if fm_level is not None:
            ax.axhline(100 * fm_level[metric], color="gray", linestyle=style, linewidth=1,
                       label=f"FM alone {metric}")
    ax.set_xlabel("online env steps")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=8)
    ax.set_title(f"Success vs online env steps ({meta.get('n_episodes')} episodes, 95% Wilson CIs)")
    fig.tight_layout()
    fig.savefig(png, format="png", dpi=120)
    plt.close(fig)


class SuccessCurve:
    """One run's curve: its points and the FM's level, both files rewritten (``write_curve``) on each change.

    A resumed run keeps the points of its ``curve.json`` up to ``env_steps`` (its checkpoint's) and the FM
    level; evaluations (``ev``) are ``online.evaluation.evaluate_planner`` results.
    """

    def __init__(self, output_dir: Path, meta: dict, resume: bool = False, env_steps: int = 0):
        self.output_dir, self.meta = Path(output_dir), meta
        path = self.output_dir / CURVE_JSON
        curve = json.loads(path.read_text()) if resume and path.is_file() else {}
        self.points: list[dict] = [p for p in curve.get("points", []) if p["env_steps"] <= env_steps]
        self.fm_level: dict | None = curve.get("fm")

    def add_point(self, env_steps: int, updates: int, ev: dict) -> None:
        self.points.append({"env_steps": env_steps, "updates": updates,
                            "end": ev["eval_end_success"], "anytime": ev["eval_anytime_success"],
                            "end_ci": ev["eval_end_ci"], "anytime_ci": ev["eval_anytime_ci"]})
        write_curve(self.output_dir, self.points, self.fm_level, self.meta)

    def set_fm_level(self, ev: dict) -> None:
        self.fm_level = {"end": ev["eval_end_success"], "anytime": ev["eval_anytime_success"],
                         "end_ci": ev["eval_end_ci"], "anytime_ci": ev["eval_anytime_ci"]}
        write_curve(self.output_dir, self.points, self.fm_level, self.meta)
