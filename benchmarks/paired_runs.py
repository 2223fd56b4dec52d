"""Paired comparison across evaluation runs: every policy of several ``results.json`` files (flowmpc-eval,
the demo or its benchmarks) against one baseline, on the env seeds both ran (exact sign test).

    python benchmarks/paired_runs.py --runs=[outputs/bench_fm_vs_flowmpc,outputs/bench_latent] \\
        --label=[state,latent] --baseline=state/FM

A run is a folder holding ``results.json`` (or the file itself); its policies are named
``<run label>/<policy label>``. ``--pooled=true`` pools runs of the same policies (trainings with other
seeds): ``--baseline`` is then a policy label every run has, each other label is paired with it inside each
run, and the pairs of all runs make one sign test:

    python benchmarks/paired_runs.py --runs=[outputs/bench_rgb_seed1,outputs/bench_rgb_seed2] \\
        --label=[seed1,seed2] --baseline=FM --pooled=true

Runs given the same label are one run: the policies of all of them, and a policy evaluated in several of them
(``flowmpc-eval`` over seed ranges, one process each) has the episodes of every part, which must not share a
seed:

    python benchmarks/paired_runs.py --runs=[eval_fm_a,eval_fm_b,eval_mpc_a,eval_mpc_b] \\
        --label=[seed2,seed2,seed2,seed2] --baseline=seed2/FM
"""

from dataclasses import dataclass, field
from pathlib import Path

from lerobot_flowmpc.cli_config import parse_cli
from lerobot_flowmpc.compat import reports_errors
from lerobot_flowmpc.eval.metrics import markdown_table, paired_table, pooled_paired_table


@dataclass
class PairedRunsConfig:
    """Compare the policies of several evaluation runs on their common seeds."""

    # Evaluation runs: folders holding results.json, or the files.
    runs: list[Path] = field(default_factory=list)
    # A short name per run, used as the prefix of its policies' labels; runs with the same name are joined.
    label: list[str] = field(default_factory=list)
    # The policy every other one is compared with, "<run label>/<policy label>" (default: the first policy).
    baseline: str | None = None
    # Pool the runs: --baseline is a policy label every run has; each label is paired with it inside each run.
    pooled: bool = False

    @reports_errors
    def __post_init__(self) -> None:
        if not self.runs or len(self.label) != len(self.runs):
            raise ValueError(f"got {len(self.runs)} --runs and {len(self.label)} --label: give one name per "
                             "run")


def load(runs: list[Path], names: list[str]) -> dict[str, dict[str, dict]]:
    """``{run label: {policy label: result}}`` over every run, in order; runs with the same label joined."""
    import json

    parts: dict[str, dict[str, list[tuple[Path, dict]]]] = {}  # run label -> policy label -> its parts
    for run, name in zip(runs, names, strict=True):
        path = run / "results.json" if run.is_dir() else run
        if not path.is_file():
            raise SystemExit(f"no results.json at {run}: pass an evaluation output folder or its "
                             "results.json")
        for label, result in json.loads(path.read_text())["results"].items():
            parts.setdefault(name, {}).setdefault(label, []).append((run, result))
    return {name: {label: join(name, label, found) for label, found in policies.items()}
            for name, policies in parts.items()}


def join(name: str, label: str, parts: list[tuple[Path, dict]]) -> dict:
    """One policy's result from its parts (results of disjoint seed ranges), episodes in the parts' order."""
    if len(parts) == 1:
        return parts[0][1]
    from lerobot_flowmpc.eval.metrics import EpisodeResult, aggregate

    found = [(run, e) for run, result in parts for e in result["episodes"]]  # (part, episode) in order
    seen: dict[int, Path] = {}
    for run, episode in found:
        if episode["seed"] in seen:
            raise SystemExit(f"{name}/{label}: seed {episode['seed']} is in both {seen[episode['seed']]} and "
                             f"{run}; give runs of other seeds (or other policies) the same --label only")
        seen[episode["seed"]] = run
    episodes = [e for _, e in found]
    return {**aggregate([EpisodeResult(**e) for e in episodes]), "episodes": episodes}


def main(argv: list[str] | None = None) -> str:
    cfg = parse_cli(PairedRunsConfig, argv)
    runs = load(cfg.runs, cfg.label)
    if cfg.pooled:
        try:
            text = pooled_paired_table(runs, cfg.baseline or next(iter(runs[cfg.label[0]])))
        except ValueError as err:
            raise SystemExit(str(err)) from None
    else:
        results = {f"{name}/{label}": res for name, policies in runs.items()
                   for label, res in policies.items()}
        baseline = cfg.baseline or next(iter(results))
        if baseline not in results:
            raise SystemExit(f"--baseline={baseline!r} is none of {sorted(results)}")
        text = markdown_table(results) + "\nPaired on the common seeds:\n\n" + paired_table(results, baseline)
    print(text)
    return text


if __name__ == "__main__":
    main()
