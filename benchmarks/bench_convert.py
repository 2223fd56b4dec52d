"""Conversion throughput and peak memory: our converter vs ManiSkill's `convert_to_lerobot.py`, same file.

Records a PickCube-v1 trajectory file once with ManiSkill's `RecordEpisode` (obs_mode "rgb", the layout
ManiSkill's converter reads; random actions, reward_mode "sparse") and cuts copies with the first k episodes.
Each converter then runs as its own subprocess on each copy; wall time (process start to exit, imports
included) gives frames/s, `os.wait4` gives the child's peak RSS.

- ours (video): `datasets_scripts/convert_maniskill.py` (AV1 video via LeRobot's streaming encoder; writes
  state, action, next.reward, next.done, next.success, stats, env metadata).
- ours (image): the same with `--image` (PNG frames).
- maniskill: `python -m mani_skill.trajectory.convert_to_lerobot --fps 20 --image-size WxH` (camera size, so
  it does not upscale to its 640x480 default; writes qpos as state and actions only, mp4v video).

Usage: python benchmarks/bench_convert.py [--episodes 5,20] [--camera 128] [--workdir outputs/bench_convert]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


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
    """Copy of trajectory file `src` holding only its first k episodes."""
    import h5py

    meta = json.loads(src.with_suffix(".json").read_text())
    meta["episodes"] = meta["episodes"][:k]
    with h5py.File(src, "r") as fi, h5py.File(dst, "w") as fo:
        for ep in meta["episodes"]:
            fi.copy(fi[f"traj_{ep['episode_id']}"], fo, name=f"traj_{ep['episode_id']}")
    dst.with_suffix(".json").write_text(json.dumps(meta))
    return dst


def run(cmd: list[str], env: dict[str, str], log: Path) -> tuple[float, float, int]:
    """Run `cmd` (stdout+stderr to `log`); -> (wall seconds, peak RSS MiB of that child, exit code)."""
    with open(log, "w") as out:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT, cwd=REPO)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
    code = os.waitstatus_to_exitcode(status)
    if code != 0:
        print(f"FAILED ({code}): {' '.join(cmd)}\n{log.read_text()[-2000:]}", file=sys.stderr)
    return wall, usage.ru_maxrss / 1024, code  # Linux ru_maxrss is KiB


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", default="5,20", help="comma-separated episode counts to convert")
    p.add_argument("--steps", type=int, default=50, help="steps per episode")
    p.add_argument("--camera", type=int, default=128, help="square camera size in pixels")
    p.add_argument("--workdir", default="outputs/bench_convert", help="scratch folder (kept: the recording)")
    p.add_argument("--record_to", default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.record_to:
        record(Path(args.record_to), int(args.episodes), args.camera, args.steps)
        return 0
    counts = sorted({int(c) for c in args.episodes.split(",")})
    work = (REPO / args.workdir).resolve()
    work.mkdir(parents=True, exist_ok=True)
    src = work / f"pickcube_rgb_{args.camera}_{max(counts)}x{args.steps}.h5"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    env.setdefault("OMP_NUM_THREADS", "1")
    if (
        not src.exists()
    ):  # in a child, so this process stays small (a child's peak RSS starts at its parent's)
        subprocess.run(
            [
                sys.executable,
                __file__,
                "--record_to",
                str(src),
                "--episodes",
                str(max(counts)),
                "--steps",
                str(args.steps),
                "--camera",
                str(args.camera),
            ],
            env=env,
            check=True,
            cwd=REPO,
        )

    startup = {}
    rows = []
    for k in counts:
        h5 = first_k(src, k, work / f"first_{k}.h5")
        frames = k * args.steps
        out = work / "out"
        converters = {
            "ours (video)": [
                sys.executable,
                "datasets_scripts/convert_maniskill.py",
                str(h5),
                "--root",
                "{out}",
            ],
            "ours (image)": [
                sys.executable,
                "datasets_scripts/convert_maniskill.py",
                str(h5),
                "--root",
                "{out}",
                "--image",
            ],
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
                f"{args.camera}x{args.camera}",
            ],
        }
        for name, cmd in converters.items():
            if name not in startup:  # interpreter start + imports: the same CLI with --help
                startup[name] = run(cmd[:3] + ["--help"], env, work / "last.log")[0]
            shutil.rmtree(out, ignore_errors=True)
            wall, rss, rc = run([c.replace("{out}", str(out)) for c in cmd], env, work / "last.log")
            size = (
                sum(f.stat().st_size for f in out.rglob("*") if f.is_file()) / 2**20 if out.exists() else 0.0
            )
            fps = frames / wall if rc == 0 else float("nan")
            conv = wall - startup[name]  # n/a when start-up noise swamps the conversion itself
            fps_conv = frames / conv if rc == 0 and conv > 0.2 * wall else float("nan")
            rows.append((k, frames, name, wall, fps, fps_conv, rss, size, rc))
        shutil.rmtree(out, ignore_errors=True)

    print(
        f"\nPickCube-v1, obs_mode rgb, {args.camera}x{args.camera} camera, {args.steps} steps/episode, "
        f"{os.cpu_count()} CPUs. frames/s: whole CLI run; 'excl. start': minus the CLI's --help time "
        f"(interpreter + imports: " + ", ".join(f"{n} {t:.1f} s" for n, t in startup.items()) + ")\n"
    )
    print(
        f"{'episodes':>8} {'frames':>6}  {'converter':<13} {'wall s':>7} {'frames/s':>8} {'excl. start':>11} "
        f"{'peak RSS MiB':>12} {'out MiB':>7} {'speed/MS':>8} {'speed/MS excl.':>14} {'RSS/MS':>6}"
    )
    for k in counts:
        ms = next(r for r in rows if r[0] == k and r[2] == "maniskill")
        for r in (r for r in rows if r[0] == k):
            print(
                f"{r[0]:>8} {r[1]:>6}  {r[2]:<13} {r[3]:>7.1f} {r[4]:>8.1f} {r[5]:>11.1f} {r[6]:>12.0f} "
                f"{r[7]:>7.2f} {r[4] / ms[4]:>7.2f}x {r[5] / ms[5]:>13.2f}x {r[6] / ms[6]:>5.2f}x"
                + ("" if r[8] == 0 else "  FAILED")
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
