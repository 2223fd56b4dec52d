"""How the pipeline runs its stages as subprocesses: one CLI at a time (``run_stage``), several at once
(``run_parallel``), and the evaluation split into seed ranges over processes (``evaluate_in_processes``).

Every stage gets one torch thread (``stage_env``), so on an N-core machine N evaluation processes fill it.
An evaluation is split by seed ranges, not by policy: the planner costs several times the FM per episode, so
one process per policy would leave the cores idle while the slowest one finishes. Policies of one group
(the same episodes) evaluated with the same overrides, e.g. the FM and the planner, share each range's
process, which saves a start-up (about 10 s of imports and env creation on a 2-core CPU) per range.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path


def stage_env() -> dict[str, str]:
    """A stage's environment: one thread per stage; LeRobotDataset windows from cached columns (the same
    items, compat.column_cache)."""
    return {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1"),
            "FLOWMPC_COLUMN_CACHE": os.environ.get("FLOWMPC_COLUMN_CACHE", "1")}


def echo(cmd: list[str]) -> None:
    print("$ " + " ".join(cmd[1:] if cmd[0] == sys.executable else cmd), flush=True)


def run_stage(cmd: list[str], log_path: Path, quiet: bool) -> None:
    """Run a CLI stage, echoing its output (or only its tail when quiet) and keeping a log file."""
    echo(cmd)
    tail: list[str] = []
    with open(log_path, "w") as log, subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=stage_env(), bufsize=1
    ) as proc:
        for line in proc.stdout:
            log.write(line)
            tail = (tail + [line])[-30:]
            if not quiet:
                print(line, end="", flush=True)
        proc.wait()
    if proc.returncode != 0:
        sys.stdout.write("".join(tail))
        raise SystemExit(f"stage failed (exit {proc.returncode}): {' '.join(cmd[1:4])} ... see {log_path}")


def run_parallel(jobs: list[tuple[list[str], Path]], workers: int) -> None:
    """Run the ``(command, log file)`` jobs, at most ``workers`` at once (one torch thread each, as
    ``run_stage``); on a failure the others are stopped and its log's tail is printed."""
    env = stage_env()
    pending, running = list(jobs), []
    try:
        while pending or running:
            while pending and len(running) < workers:
                cmd, log_path = pending.pop(0)
                echo(cmd)
                log = open(log_path, "w")  # noqa: SIM115 - closed when the process ends
                running.append((subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env), log,
                                log_path))
            time.sleep(0.5)
            for job in [j for j in running if j[0].poll() is not None]:
                proc, log, log_path = job
                log.close()
                running.remove(job)
                if proc.returncode != 0:
                    sys.stdout.write("".join(log_path.read_text().splitlines(keepends=True)[-30:]))
                    raise SystemExit(f"stage failed (exit {proc.returncode}): {' '.join(proc.args[1:4])} ... "
                                     f"see {log_path}")
    finally:
        for proc, log, _ in running:
            proc.kill()
            proc.wait()
            log.close()


def seed_ranges(n_episodes: int, parts: int, batch: int, start: int) -> list[tuple[int, int]]:
    """``(first seed, episodes)`` of at most ``parts`` contiguous ranges covering seeds ``start ..
    start + n_episodes - 1``, each a whole number of ``batch``-env rollouts except the last."""
    per_part = -(-n_episodes // max(1, parts))  # ceil
    per_part = -(-per_part // batch) * batch  # rounded up to whole batches
    return [(start + first, min(per_part, n_episodes - first)) for first in range(0, n_episodes, per_part)]


def merge_parts(variant, parts: list[dict]) -> dict:
    """One variant's result from the results of its seed ranges (in seed order), as ``evaluate_variants``
    gives it for all the seeds at once; ``eval_s`` is the parts' sum."""
    from lerobot_flowmpc.eval.metrics import EpisodeResult
    from lerobot_flowmpc.eval.rollouts import variant_result

    episodes = [EpisodeResult(**e) for part in parts for e in part["episodes"]]
    return variant_result(variant, episodes, sum(part["eval_s"] for part in parts))


def evaluate_in_processes(groups: list[tuple[list, int]], env_args: list[str], batch: int, start_seed: int,
                          parts_dir: Path, logs: Path, workers: int) -> dict[str, dict]:
    """``flowmpc-eval`` on ``workers`` seed ranges of each variant (groups: variants and their episode count,
    seeds ``start_seed``+), ``workers`` processes at a time; returns ``{label: result}`` in the variants'
    order, as ``evaluate_variants``. Variants of one group with the same overrides share a process per seed
    range (one start-up, one env), each evaluated after ``set_seed(first seed of the range)``, so the
    episodes do not depend on what shares its process. Labels must be unique (results are merged by
    label)."""
    labels = [v.label for variants, _ in groups for v in variants]
    if len(set(labels)) != len(labels):
        raise ValueError(f"variant labels must be unique, got {labels}: give each variant its own label")
    jobs, outs = [], {}
    for variants, n_episodes in groups:
        same_overrides: dict[tuple[str, ...], list] = {}
        for variant in variants:
            same_overrides.setdefault(tuple(variant.overrides), []).append(variant)
        for overrides, shared in same_overrides.items():
            flags = [*(f"--policy.path={v.path}" for v in shared), *(f"--label={v.label}" for v in shared),
                     *(f"--policy.{o.removeprefix('--')}" for o in overrides)]
            for first, n in seed_ranges(n_episodes, workers, batch, start_seed):
                out = parts_dir / f"{len(jobs):02d}"
                jobs.append(([sys.executable, "-m", "lerobot_flowmpc.eval.cli", *env_args, *flags,
                              f"--n_episodes={n}", f"--batch_size={batch}", f"--seed={first}",
                              f"--output_dir={out}"], logs / f"eval_{len(jobs):02d}.log"))
                for v in shared:
                    outs.setdefault(v.label, []).append(out)
    run_parallel(jobs, workers)
    return {v.label: merge_parts(v, [json.loads((out / "results.json").read_text())["results"][v.label]
                                     for out in outs[v.label]])
            for variants, _ in groups for v in variants}
