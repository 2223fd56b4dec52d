"""The branched-outcome route as one command, from the output folder of ``bench_fm_vs_flowmpc.py``: branch the
FM's first chunk at many training seeds, fine-tune the online world model's Q heads on the real outcomes, then
evaluate ``rerank`` by that Q at the episode's first chunk beside the FM, paired on the same seeds.

Stages (the rollouts in subprocesses, one per core at a time, ``logs/`` keeping their output; the fine-tune in
this process):

1. branched rollouts (``chunk_ranking.py``, one seed range per process, into ``branches/NN``): at each
   seed ``branch_seed`` .. ``branch_seed + branch_points - 1`` the FM proposes ``num_chunks`` chunks at
   t = 0, env k executes chunk k, then the FM runs every env to the end: one real outcome per chunk;
2. ``finetune_q_on_branches.py`` on all of them -> ``q_on_branches/`` (first, with two or more processes, its
   table of each process's points scored by Q fine-tuned on the others' points);
3. ``flowmpc-eval`` of the run's FM and of ``q_on_branches`` with ``--policy.mode=rerank
   --policy.rerank_score=q --policy.rerank_chunks=1`` on ``eval_episodes`` seeds from ``eval_seed`` ->
   ``results.md`` (paired sign test against the FM), ``results.json``, ``comparison.png``.

    python benchmarks/bench_fm_vs_flowmpc.py --output_dir=outputs/bench_rgb --obs_mode=rgb \\
        --size.type=bench_rgb --ablations=false
    python benchmarks/bench_branched_q.py --run_dir=outputs/bench_rgb --output_dir=outputs/bench_rgb_branched

On a 2-core CPU with the camera preset a branch point costs about 55 s of one core (16 rollouts of 50 steps),
so the default 370 points take about 2.8 hours, the fine-tune about 10 minutes and the evaluation about 13.
The defaults are the eighteenth run's (docs/results.md): branch seeds 201000-201369 (validation seeds of the
benchmark, never its reported ones), 16 chunks, the fine-tune's own defaults.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from lerobot_flowmpc import compat
from lerobot_flowmpc.cli_config import parse_cli
from lerobot_flowmpc.demo.pipeline import CKPT, env_args, write_results
from lerobot_flowmpc.demo.processes import evaluate_in_processes, run_parallel, seed_ranges
from lerobot_flowmpc.eval import evaluate
from lerobot_flowmpc.paths import check_new_output_dir

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))  # the branch points' table and the fine-tune
from chunk_ranking import load_parts, print_table  # noqa: E402
from finetune_q_on_branches import main as finetune_q_main  # noqa: E402

# The evaluated policy: rerank by the fine-tuned Q, at the episode's first chunk only (where it was fitted).
LABEL = "FlowMPC rerank-q fine-tuned on branches (first chunk)"  # no comma: flowmpc-eval splits labels on it
RERANK_FIRST = ["--mode=rerank", "--rerank_score=q", "--rerank_chunks=1"]


@dataclass
class BranchedQConfig:
    """Branch, fine-tune Q, evaluate: the branched-outcome route from a benchmark's output folder."""

    # Output folder of bench_fm_vs_flowmpc.py (its summary.json, fm/ and flowmpc_online/ checkpoints).
    run_dir: Path | None = None
    # New folder for the branch points, the fine-tuned checkpoint, the evaluation and logs/.
    output_dir: Path | None = None
    # Branch points, one seed each (the FM's first chunk branched): seeds branch_seed .. + branch_points - 1.
    branch_points: int = 370
    # First branch seed (the fine-tune's training data: keep it apart from the evaluation seeds).
    branch_seed: int = 201_000
    # K, FM chunks per branch point (one env and one real outcome each).
    num_chunks: int = 16
    # Episodes per evaluated policy.
    eval_episodes: int = 200
    # First evaluation seed (100000: the benchmark's reported seeds).
    eval_seed: int = 100_000
    # Parallel envs per evaluation process.
    eval_batch: int = 10
    # Processes at once, one torch thread each (0: one per CPU core).
    jobs: int = 0

    @compat.reports_errors
    def __post_init__(self) -> None:
        if self.run_dir is None or self.output_dir is None:
            raise ValueError("pass --run_dir=<bench_fm_vs_flowmpc.py output folder> and a new --output_dir")
        if min(self.branch_points, self.eval_episodes, self.eval_batch) < 1 or self.num_chunks < 2:
            raise ValueError(f"branch_points={self.branch_points}, num_chunks={self.num_chunks}, "
                             f"eval_episodes={self.eval_episodes}, eval_batch={self.eval_batch}: need "
                             "num_chunks >= 2 and the others >= 1; fix --branch_points / --num_chunks / "
                             "--eval_episodes / --eval_batch")
        if self.jobs < 0:
            raise ValueError(f"jobs={self.jobs}: must be >= 0 (0: one per core); fix --jobs")
        branch = range(self.branch_seed, self.branch_seed + self.branch_points)
        held = range(self.eval_seed, self.eval_seed + self.eval_episodes)
        if branch.start < held.stop and held.start < branch.stop:
            raise ValueError(f"branch seeds {branch.start}-{branch.stop - 1} overlap the evaluation seeds "
                             f"{held.start}-{held.stop - 1}: the fine-tune would train on the seeds it is "
                             "judged on; move --branch_seed")


def run_env_args(run_dir: Path) -> list[str]:
    """The ``--env.*`` flags the benchmark at ``run_dir`` evaluated with (its summary.json), after checking
    that its FM and online checkpoints are there."""
    summary = run_dir / "summary.json"
    if not summary.is_file():
        raise SystemExit(f"{summary} not found: pass --run_dir=<an output folder of bench_fm_vs_flowmpc.py "
                         "that ran to the end>")
    for stage in ("fm", "flowmpc_online"):
        if not (run_dir / stage / CKPT).is_dir():
            raise SystemExit(f"{run_dir / stage / CKPT} not found: --run_dir must hold the benchmark's "
                             "checkpoints")
    s = json.loads(summary.read_text())
    try:
        return env_args(s["task"], s["obs_mode"], s["size"]["episode_length"], s["size"]["camera_size"])
    except (KeyError, TypeError):
        raise SystemExit(f"{summary} does not name the task, obs_mode and sizes: pass --run_dir=<an output "
                         "folder of bench_fm_vs_flowmpc.py>") from None


def main(argv: list[str] | None = None) -> dict[str, dict]:
    cfg = parse_cli(BranchedQConfig, argv)
    out = check_new_output_dir(cfg.output_dir)
    envs = run_env_args(cfg.run_dir)
    online, fm = cfg.run_dir / "flowmpc_online" / CKPT, cfg.run_dir / "fm" / CKPT
    workers = cfg.jobs or os.cpu_count() or 1
    logs = out / "logs"
    logs.mkdir(parents=True)
    t0 = time.perf_counter()

    print(f"=== [1/3] branched rollouts: {cfg.branch_points} points x {cfg.num_chunks} chunks, seeds "
          f"{cfg.branch_seed}+ ===", flush=True)
    ranges = seed_ranges(cfg.branch_points, workers, 1, cfg.branch_seed)
    print(f"{len(ranges)} processes; their progress bars: {logs}/branches_*.log", flush=True)
    parts = [out / "branches" / f"{k:02d}" for k in range(len(ranges))]
    branch = [sys.executable, str(HERE / "chunk_ranking.py"), f"--policy_path={online}", *envs,
              f"--num_chunks={cfg.num_chunks}", "--branch_steps=[0]"]
    run_parallel([([*branch, f"--seed={first}", f"--n_seeds={n}", f"--output_dir={part}"],
                   logs / f"branches_{k:02d}.log")
                  for k, ((first, n), part) in enumerate(zip(ranges, parts, strict=True))], workers)
    print_table(load_parts(parts), f"{online} (before fine-tuning)")

    print(f"\n=== [2/3] Q fine-tuned on the branched outcomes  (elapsed {time.perf_counter() - t0:.0f}s) ===",
          flush=True)
    tuned = out / "q_on_branches"
    samples = ",".join(map(str, parts))
    finetune_q_main([f"--policy_path={online}", f"--samples=[{samples}]", f"--output_dir={tuned}"])

    print(f"\n=== [3/3] evaluation: FM vs {LABEL}, {cfg.eval_episodes} seeds from {cfg.eval_seed}  (elapsed "
          f"{time.perf_counter() - t0:.0f}s) ===", flush=True)
    variants = [evaluate.Variant("FM", str(fm)), evaluate.Variant(LABEL, str(tuned), RERANK_FIRST)]
    results = evaluate_in_processes([(variants, cfg.eval_episodes)], envs, cfg.eval_batch, cfg.eval_seed,
                                    out / "eval_parts", logs, workers)
    options = {k: str(v) if isinstance(v, Path) else v for k, v in asdict(cfg).items()}
    write_results(out, results, evaluate.parse_env_config(envs), cfg.eval_episodes, cfg.eval_seed,
                  options=options, workers=workers)  # seed ranges, hence episodes, depend on workers
    print(f"\nDone in {(time.perf_counter() - t0) / 60:.1f} min; {out}/results.md:\n")
    print((out / "results.md").read_text())
    return results


if __name__ == "__main__":
    main()
