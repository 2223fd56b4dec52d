"""Conversion throughput and peak memory: our converter vs ManiSkill's `convert_to_lerobot.py`, same file.

Records a PickCube-v1 trajectory file once with ManiSkill's `RecordEpisode` (obs_mode "rgb", the layout
ManiSkill's converter reads; random actions, reward_mode "sparse") and cuts copies with the first k episodes
(`--recorded=N` records only N; copies with more episodes repeat them cyclically under new ids, which costs
every converter the same work as new episodes, so large counts need no long recording).
Each converter then runs as its own `nice`d subprocess on each copy, all converters back to back and the
whole round repeated (`--repeats=N`), so they see the same machine load; the table shows each converter's
fastest round (the least disturbed by other load) and lists the wall time of every round.
Wall time (process start to exit, imports included) gives frames/s; `os.wait4` gives the child's CPU time
and peak RSS.

What each writes (compare like with like):
- ours h264: `flowmpc-convert` (`datasets_scripts/convert_maniskill.py`) defaults: H.264 (x264 "ultrafast",
  CRF 26) streamed to an encoder process per camera; writes state, action, next.reward, next.done,
  next.success, full LeRobot stats (quantiles over every frame), env metadata. The codec closest in speed to
  ManiSkill's mp4v among those LeRobot accepts (mp4v / MPEG-4 part 2 is not one of them).
- ours av1: the same with `--dataset.writer.vcodec=libsvtav1` (LeRobot's default codec, preset 12, CRF 30).
- ours image: the same with `--dataset.video=false` (PNG frames embedded in the parquet files, lossless).
- before (with `--before=DIR`): the converter of another checkout with its own defaults.
- maniskill: `python -m mani_skill.trajectory.convert_to_lerobot --fps 20 --image-size WxH` (camera size, so
  it does not upscale to its 640x480 default): qpos as state and actions only, OpenCV mp4v video, one video
  file per episode, stats without quantiles; it loads every episode into memory first.

Usage: python benchmarks/bench_convert.py [--n_episodes=[5,20]] [--repeats=2] [--camera=128]
       [--converters="[ours h264]"] [--recorded=20]
       [--output_dir=outputs/bench_convert]

``--help`` lists the options (``ConvertBenchConfig``).
"""

import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lerobot_flowmpc.cli_config import parse_cli
from lerobot_flowmpc.compat import reports_errors

REPO = Path(__file__).resolve().parents[1]
# The converters timed ("before" too with --before); maniskill, the reference, is always timed.
CONVERTERS = ("ours h264", "ours av1", "ours image", "maniskill")


@dataclass
class ConvertBenchConfig:
    """Conversion throughput and peak memory of each converter on copies of one recorded file."""

    # Episode counts to convert (e.g. --n_episodes=[5,20]).
    n_episodes: list[int] = field(default_factory=lambda: [5, 20])
    # Rounds of all converters back to back.
    repeats: int = 2
    # Episodes to record; None: the largest count.
    recorded: int | None = None
    # Steps per episode.
    steps: int = 50
    # Square camera size in pixels.
    camera: int = 128
    # Scratch folder (kept: the recording).
    output_dir: str = "outputs/bench_convert"
    # Another checkout of this repo (e.g. an older commit checked out elsewhere): its converter, with its
    # defaults, is timed too as 'before'.
    before: str | None = None
    # Subset of converters to time (e.g. --converters="[ours h264]"); None: all; 'maniskill' is always timed.
    converters: list[str] | None = None
    # Internal: record the trajectory file to this path (.h5) and exit (the benchmark's own child process).
    record_to: str | None = None

    @reports_errors
    def __post_init__(self) -> None:
        if not self.n_episodes:
            raise ValueError("n_episodes=[]: name at least one episode count; fix --n_episodes")
        if self.repeats < 1:
            raise ValueError(f"repeats={self.repeats}: must be >= 1; fix --repeats")
        recorded = self.recorded or max(self.n_episodes)
        if recorded < 1:
            source = "" if self.recorded else f" (the largest of n_episodes={self.n_episodes})"
            raise ValueError(f"recorded={recorded}{source}: must be >= 1; fix --recorded or --n_episodes")
        known = CONVERTERS + (("before",) if self.before else ())
        unknown = {c.strip() for c in self.converters or ()} - set(known)
        if unknown:
            raise ValueError(f"converters={self.converters}: unknown {sorted(unknown)}, pick from "
                             f"{sorted(known)}; fix --converters")


def record(path: Path, episodes: int, camera: int, steps: int) -> Path:
    """Record `episodes` random-action episodes of PickCube-v1 (obs_mode rgb) to `path`.h5/.json."""
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401
    import torch
    from mani_skill.utils.wrappers.record import RecordEpisode
    from tqdm import tqdm

    env = gym.make(
        "PickCube-v1",
        obs_mode="rgb",
        control_mode="pd_ee_delta_pos",
        reward_mode="sparse",
        sensor_configs=dict(width=camera, height=camera),
        sim_backend="physx_cpu",
        render_backend="cpu",
        max_episode_steps=steps,
    )
    env = RecordEpisode(
        env,
        output_dir=str(path.parent),
        trajectory_name=path.stem,
        save_video=False,
        source_type="rl",
        source_desc="random actions (benchmark)",
    )
    rng = np.random.default_rng(0)
    for ep in tqdm(range(episodes), desc="record", unit="ep"):
        env.reset(seed=ep)
        for _ in range(steps):
            env.step(torch.from_numpy(rng.uniform(-1, 1, (1, 4)).astype(np.float32)))
    env.close()
    return path.with_suffix(".h5")


def first_k(src: Path, k: int, dst: Path) -> Path:
    """Copy of trajectory file `src` holding its first k episodes (recorded ones repeated when k is
    larger)."""
    import h5py

    meta = json.loads(src.with_suffix(".json").read_text())
    recorded = meta["episodes"]
    meta["episodes"] = [{**recorded[i % len(recorded)], "episode_id": i} for i in range(k)]
    with h5py.File(src, "r") as fi, h5py.File(dst, "w") as fo:
        for i in range(k):
            fi.copy(fi[f"traj_{recorded[i % len(recorded)]['episode_id']}"], fo, name=f"traj_{i}")
    dst.with_suffix(".json").write_text(json.dumps(meta))
    return dst


def run(cmd: list[str], env: dict[str, str], log: Path) -> tuple[float, float, float, int]:
    """Run `cmd` niced (stdout+stderr to `log`); -> (wall s, CPU s, peak RSS MiB of that child, exit code)."""
    with open(log, "w") as out:
        t0 = time.perf_counter()
        proc = subprocess.Popen(
            cmd, env=env, stdout=out, stderr=subprocess.STDOUT, cwd=REPO, preexec_fn=lambda: os.nice(10)
        )
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
    code = os.waitstatus_to_exitcode(status)
    if code != 0:
        print(f"FAILED ({code}): {' '.join(cmd)}\n{log.read_text()[-2000:]}", file=sys.stderr)
    return wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024, code  # ru_maxrss is KiB


def converters(
    h5: Path, camera: int, before: Path | None = None, only: set[str] | None = None
) -> dict[str, list[str]]:
    """Command line of each converter ("{out}" = output folder); `before`: another checkout of this repo;
    `only`: names to keep (maniskill, the reference, and before are always kept)."""
    ours = [sys.executable, "datasets_scripts/convert_maniskill.py", f"--traj_path={h5}",
            "--dataset.root={out}"]
    # `before` takes the flags of this checkout (flowmpc-convert's, not the older argparse ones).
    old = {} if before is None else {"before": [sys.executable, str(before / ours[1])] + ours[2:]}
    cmds = old | {
        "ours h264": ours,
        "ours av1": ours + ["--dataset.writer.vcodec=libsvtav1"],
        "ours image": ours + ["--dataset.video=false"],
        "maniskill": [
            sys.executable,
            "-m",
            "mani_skill.trajectory.convert_to_lerobot",
            "--traj-path",
            str(h5),
            "--output-dir",
            "{out}",
            "--fps",
            "20",
            "--image-size",
            f"{camera}x{camera}",
        ],
    }
    if only is not None:
        unknown = only - set(cmds)
        if unknown:
            raise SystemExit(f"error: unknown converters {sorted(unknown)}; pick from {sorted(cmds)}")
        cmds = {k: v for k, v in cmds.items() if k in only or k in ("maniskill", "before")}
    return cmds


def main(argv: list[str] | None = None) -> int:
    args = parse_cli(ConvertBenchConfig, argv)
    recorded = args.recorded or max(args.n_episodes)
    if args.record_to:
        record(Path(args.record_to), recorded, args.camera, args.steps)
        return 0
    counts = sorted(set(args.n_episodes))
    work = (REPO / args.output_dir).resolve()
    work.mkdir(parents=True, exist_ok=True)
    src = work / f"pickcube_rgb_{args.camera}_{recorded}x{args.steps}.h5"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    env.setdefault("OMP_NUM_THREADS", "1")
    before = Path(args.before).resolve() if args.before else None
    only = None if args.converters is None else {c.strip() for c in args.converters}
    envs = {"before": {**env, "PYTHONPATH": os.pathsep.join([str(before), os.environ.get("PYTHONPATH", "")])}}
    # Recording runs in a child, so this process stays small (a child's peak RSS starts at its parent's).
    if not src.exists():
        subprocess.run(
            [sys.executable, __file__, f"--record_to={src}", f"--recorded={recorded}"]
            + [f"--steps={args.steps}", f"--camera={args.camera}"],
            env=env,
            check=True,
            cwd=REPO,
        )

    out = work / "out"
    startup: dict[str, float] = {}  # interpreter start + imports: each CLI with --help
    for name, cmd in converters(src, args.camera, before, only).items():
        key = name.split()[0]
        if key not in startup:  # best of two runs (the first may compile bytecode)
            cmd_help, env_k = cmd[:3] + ["--help"], envs.get(name, env)
            startup[key] = min(run(cmd_help, env_k, work / "last.log")[0] for _ in range(2))
    rows = []
    for k in counts:
        h5 = first_k(src, k, work / f"first_{k}.h5")
        frames = k * args.steps
        runs: dict[str, list[tuple[float, float, float, float, int]]] = {}
        for _ in range(args.repeats):
            for name, cmd in converters(h5, args.camera, before, only).items():
                shutil.rmtree(out, ignore_errors=True)
                cmd = [c.replace("{out}", str(out)) for c in cmd]
                wall, cpu, rss, rc = run(cmd, envs.get(name, env), work / "last.log")
                files = [f for f in out.rglob("*") if f.is_file()] if rc == 0 else []
                size = sum(f.stat().st_size for f in files) / 2**20
                runs.setdefault(name, []).append((wall, cpu, rss, size, rc))
        shutil.rmtree(out, ignore_errors=True)
        for name, rs in runs.items():
            wall, cpu, rss, size, rc = min(rs)  # the least disturbed round (the CPU is shared)
            rc = max(r[4] for r in rs)
            fps = frames / wall if rc == 0 else float("nan")
            conv = wall - startup[name.split()[0]]  # n/a when start-up noise swamps the conversion itself
            fps_conv = frames / conv if rc == 0 and conv > 0.2 * wall else float("nan")
            walls = "/".join(f"{r[0]:.1f}" for r in rs)
            rows.append((k, frames, name, wall, walls, cpu, fps, fps_conv, max(r[2] for r in rs), size, rc))

    print(
        f"\nPickCube-v1, obs_mode rgb, {args.camera}x{args.camera} camera, {args.steps} steps/episode, "
        f"{os.cpu_count()} CPUs (load average {os.getloadavg()[0]:.1f} at the end), {args.repeats} rounds, "
        "fastest round shown. frames/s: whole CLI run; 'excl. start': minus the CLI's --help time "
        "(interpreter + imports: "
        + ", ".join(f"{n} {t:.1f} s" for n, t in startup.items())
        + "); xMS: ratio to maniskill (speed: >1 = faster; RSS: <1 = smaller)\n"
    )
    head = (
        f"{'episodes':>8} {'frames':>6}  {'converter':<10} {'wall s':>6} {'(rounds)':>11} {'CPU s':>6} "
        f"{'frames/s':>8} {'excl.start':>10} {'peak RSS MiB':>12} {'out MiB':>7} {'speed xMS':>9} "
        f"{'excl. xMS':>9} {'RSS xMS':>7}"
    )
    print(head)
    for k in counts:
        ms = next(r for r in rows if r[0] == k and r[2] == "maniskill")
        for r in (r for r in rows if r[0] == k):
            print(
                f"{r[0]:>8} {r[1]:>6}  {r[2]:<10} {r[3]:>6.1f} {r[4]:>11} {r[5]:>6.1f} {r[6]:>8.1f} "
                f"{r[7]:>10.1f} {r[8]:>12.0f} {r[9]:>7.2f} {r[6] / ms[6]:>8.2f}x {r[7] / ms[7]:>8.2f}x "
                f"{r[8] / ms[8]:>6.2f}x" + ("" if r[10] == 0 else "  FAILED")
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
