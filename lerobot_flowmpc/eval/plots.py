"""Plots of ``flowmpc-eval`` results: success per variant (``comparison.png``) and over training
checkpoints (``curves.png``), both with 95% Wilson intervals."""

from __future__ import annotations

from pathlib import Path


def plot_comparison(results: dict[str, dict], png_path: Path) -> None:
    """Grouped bars of end and anytime success with 95% CI error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = list(results)
    x = range(len(labels))
    fig, ax = plt.subplots(figsize=(max(4.0, 1.4 * len(labels) + 2), 3.6))
    for offset, metric in ((-0.2, "end"), (0.2, "anytime")):
        rates = [100 * results[lbl][metric]["rate"] for lbl in labels]
        lo = [100 * (results[lbl][metric]["rate"] - results[lbl][metric]["ci_low"]) for lbl in labels]
        hi = [100 * (results[lbl][metric]["ci_high"] - results[lbl][metric]["rate"]) for lbl in labels]
        ax.bar([i + offset for i in x], rates, width=0.4, yerr=[lo, hi], capsize=4, label=f"{metric} success")
    ax.set_xticks(list(x), labels)
    ax.set_ylim(0, 105)
    ax.set_ylabel("success rate (%)")
    n = {results[lbl]["n_episodes"] for lbl in labels}
    ax.set_title(f"Success with 95% Wilson CIs ({'/'.join(map(str, sorted(n)))} episodes)")
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(png_path, dpi=120)
    plt.close(fig)


def plot_curves(curves: dict[str, list[dict]], png_path: Path) -> None:
    """Success rate vs training step per series; shaded bands are 95% Wilson intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.0, 3.8))
    for name, points in curves.items():
        steps = [p["step"] for p in points]
        for metric, style in (("end", "-"), ("anytime", "--")):
            rate = [100 * p[metric]["rate"] for p in points]
            line = ax.plot(steps, rate, style, marker="o", label=f"{name} {metric}")[0]
            ax.fill_between(
                steps,
                [100 * p[metric]["ci_low"] for p in points],
                [100 * p[metric]["ci_high"] for p in points],
                color=line.get_color(),
                alpha=0.15,
            )
    ax.set_xlabel("training step")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=8)
    ax.set_title("Success over training checkpoints (95% Wilson CIs)")
    fig.tight_layout()
    fig.savefig(png_path, dpi=120)
    plt.close(fig)
