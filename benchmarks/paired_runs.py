"""Paired comparison across evaluation runs: every policy of several ``results.json`` files (flowmpc-eval,
the demo or its benchmarks) against one baseline, on the env seeds both ran (exact sign test).

    python benchmarks/paired_runs.py --runs=[outputs/bench_fm_vs_flowmpc,outputs/bench_latent] \\
        --label=[state,latent] --baseline=state/FM

A run is a folder holding ``results.json`` (or the file itself); its policies are named
``<run label>/<policy label>``.
"""

from dataclasses import dataclass, field
from pathlib import Path

from lerobot_flowmpc.cli_config import parse_cli
from lerobot_flowmpc.compat import reports_errors
from lerobot_flowmpc.eval.metrics import markdown_table, paired_table


@dataclass
class PairedRunsConfig:
    """Compare the policies of several evaluation runs on their common seeds."""

    # Evaluation runs: folders holding results.json, or the files.
    runs: list[Path] = field(default_factory=list)
    # A short name per run, used as the prefix of its policies' labels.
    label: list[str] = field(default_factory=list)
    # The policy every other one is compared with, "<run label>/<policy label>" (default: the first policy).
    baseline: str | None = None

    @reports_errors
    def __post_init__(self) -> None:
        if not self.runs or len(self.label) != len(self.runs):
            raise ValueError(f"got {len(self.runs)} --runs and {len(self.label)} --label: give one name per "
                             "run")


def load(runs: list[Path], names: list[str]) -> dict[str, dict]:
    """``{"<run label>/<policy label>": result}`` over every run, in order."""
    import json

    results = {}
    for run, name in zip(runs, names, strict=True):
        path = run / "results.json" if run.is_dir() else run
        if not path.is_file():
            raise SystemExit(f"no results.json at {run}: pass an evaluation output folder or its "
                             "results.json")
        for label, res in json.loads(path.read_text())["results"].items():
            results[f"{name}/{label}"] = res
    return results


def main(argv: list[str] | None = None) -> str:
    cfg = parse_cli(PairedRunsConfig, argv)
    results = load(cfg.runs, cfg.label)
    baseline = cfg.baseline or next(iter(results))
    if baseline not in results:
        raise SystemExit(f"--baseline={baseline!r} is none of {sorted(results)}")
    text = markdown_table(results) + "\nPaired on the common seeds:\n\n" + paired_table(results, baseline)
    print(text)
    return text


if __name__ == "__main__":
    main()
