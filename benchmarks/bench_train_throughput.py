"""Where a ``lerobot-train`` step goes on this machine: the update against waiting for the next batch.

For a state (flat state, plus the privileged state LeRobot's diffusion needs) and an RGB (64x64 camera +
proprioception) PickCube LeRobotDataset (recorded first with the scripted expert, or reused with
``--state_root`` / ``--rgb_root``), the FM policy and LeRobot's ``diffusion`` at the same size (the demo's
U-Net 32/64/128, horizon 16, batch 32), and each dataloader worker count, it runs LeRobot's own
``lerobot-train`` for ``--steps`` steps and reads the timings LeRobot logs itself every ``--log_freq``
steps: ``updt_s`` (forward, backward, optimizer step) and ``data_s`` (the training loop waiting for its next
batch), averaged after the first ``--warmup`` steps. The table gives updates/s (1 / updt_s), steps/s
(1 / (updt_s + data_s)), samples/s and the step/update ratio (the target: at most 1.5), plus the wall time
of each run, with and without this package's column cache (``FLOWMPC_COLUMN_CACHE=1``).

    python benchmarks/bench_train_throughput.py --output_dir=outputs/bench_throughput
    python benchmarks/bench_train_throughput.py --output_dir=outputs/bench_throughput --num_workers=[1] \\
        --policies=[flow_matching] --obs_modes=[state] --steps=60 --warmup=20

LeRobot's ``diffusion`` needs ``diffusers`` (``pip install -e .[bench]``).
"""

import json
import os
import re
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from lerobot_flowmpc.cli_config import parse_cli
from lerobot_flowmpc.compat import reports_errors
from lerobot_flowmpc.envs.configuration_maniskill import OBS_MODES
from lerobot_flowmpc.paths import check_new_output_dir

POLICIES = ("flow_matching", "diffusion")
LOG_LINE = re.compile(r"step:(\d+)\S* .*updt_s:([\d.]+) data_s:([\d.]+)")


@dataclass
class ThroughputConfig:
    """Time lerobot-train steps for each dataset, policy and worker count."""

    # New folder for the datasets, the runs' logs and results.json / results.md; required.
    output_dir: Path | None = None
    # Episodes per recorded dataset (50 steps each).
    n_episodes: int = 20
    # Reuse this state dataset (a flowmpc-collect root) instead of recording one.
    state_root: Path | None = None
    # Reuse this RGB dataset (64x64 camera) instead of recording one.
    rgb_root: Path | None = None
    # Training steps per run.
    steps: int = 120
    # Steps left out of the averages (start-up, first batches).
    warmup: int = 20
    # LeRobot's log interval (its timings are averages over it).
    log_freq: int = 10
    # Batch size.
    batch_size: int = 32
    # Dataloader worker counts to compare (--num_workers of lerobot-train).
    num_workers: list[int] = field(default_factory=lambda: [0, 1, 2])
    # Policies: flow_matching (this package) and diffusion (LeRobot's).
    policies: list[str] = field(default_factory=lambda: list(POLICIES))
    # Datasets: state (ManiSkill's flat state) and rgb (camera + proprioception).
    obs_modes: list[str] = field(default_factory=lambda: ["state", "rgb"])
    # With and without this package's column cache (FLOWMPC_COLUMN_CACHE=1, compat.column_cache).
    column_cache: list[bool] = field(default_factory=lambda: [False, True])

    @reports_errors
    def __post_init__(self) -> None:
        if self.output_dir is None:
            raise ValueError("no output folder: pass --output_dir=<new folder>")
        for name in ("n_episodes", "steps", "log_freq", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)}: must be >= 1; fix --{name}")
        if not 0 <= self.warmup < self.steps - self.log_freq:
            raise ValueError(f"warmup={self.warmup}: must leave at least one log interval of the "
                             f"{self.steps} steps; fix --warmup or --steps")
        for name, allowed in (("policies", POLICIES), ("obs_modes", OBS_MODES)):
            bad = [v for v in getattr(self, name) if v not in allowed]
            if bad or not getattr(self, name):
                raise ValueError(f"{name}={getattr(self, name)}: choose from {allowed}; fix --{name}")
        if any(w < 0 for w in self.num_workers) or not self.num_workers:
            raise ValueError(f"num_workers={self.num_workers}: give counts >= 0; fix --num_workers")


def policy_args(kind: str, obs_mode: str) -> list[str]:
    """The demo's FM size for both policies (U-Net 32/64/128, horizon 16, 4 executed actions)."""
    shared = [f"--policy.type={kind}", "--policy.device=cpu", "--policy.push_to_hub=false",
              "--policy.horizon=16", "--policy.n_action_steps=4", "--policy.down_dims=[32,64,128]"]
    if kind == "flow_matching":
        shared += ["--policy.time_embed_dim=64"]
        return shared + (["--policy.vision_backbone=small_conv", "--policy.crop_shape=[56,56]"]
                         if obs_mode == "rgb" else [])
    shared += ["--policy.diffusion_step_embed_dim=64", "--policy.drop_n_last_frames=0"]
    return shared + (["--policy.crop_shape=[56,56]", "--policy.pretrained_backbone_weights=null"]
                     if obs_mode == "rgb" else [])


def record(obs_mode: str, root: Path, episodes: int) -> None:
    from lerobot_flowmpc.datasets.collect import collect_demos
    from lerobot_flowmpc.envs.configuration_maniskill import ManiSkillEnvConfig

    # LeRobot's diffusion needs an image or observation.environment_state: the state dataset has the latter.
    env_cfg = ManiSkillEnvConfig(obs_mode=obs_mode, sim_backend="cpu", camera_width=64, camera_height=64,
                                 privileged_state=obs_mode == "state")
    collect_demos(env_cfg, root, episodes, repo_id=f"local/throughput_{obs_mode}", use_videos=True)


def timings(log: str, warmup: int) -> tuple[float, float]:
    """Mean ``updt_s`` and ``data_s`` of the log lines after ``warmup`` steps."""
    rows = [(int(s), float(u), float(d)) for s, u, d in LOG_LINE.findall(log) if int(s) > warmup]
    if not rows:
        raise SystemExit("no timing line after the warm-up in the lerobot-train log: lower --warmup")
    return sum(r[1] for r in rows) / len(rows), sum(r[2] for r in rows) / len(rows)


def run(cfg: ThroughputConfig, kind: str, obs_mode: str, root: Path, workers: int, cache: bool) -> dict:
    out = cfg.output_dir / "runs" / f"{kind}_{obs_mode}_w{workers}{'_cache' if cache else ''}"
    cmd = [sys.executable, "-m", "lerobot.scripts.lerobot_train", *policy_args(kind, obs_mode),
           f"--dataset.repo_id=local/throughput_{obs_mode}", f"--dataset.root={root}", f"--steps={cfg.steps}",
           f"--batch_size={cfg.batch_size}", f"--num_workers={workers}", f"--log_freq={cfg.log_freq}",
           f"--save_freq={cfg.steps}", "--save_checkpoint=false", "--wandb.enable=false", "--seed=0",
           f"--output_dir={out}"]
    env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1"),
           "FLOWMPC_COLUMN_CACHE": "1" if cache else "0"}
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    (cfg.output_dir / "logs").mkdir(parents=True, exist_ok=True)
    (cfg.output_dir / "logs" / f"{out.name}.log").write_text(proc.stdout + proc.stderr)
    if proc.returncode != 0:
        raise SystemExit(f"lerobot-train failed for {out.name} (exit {proc.returncode}); see "
                         f"{cfg.output_dir / 'logs' / (out.name + '.log')}")
    update, data = timings(proc.stdout + proc.stderr, cfg.warmup)
    step = update + data
    return {"policy": kind, "obs": obs_mode, "workers": workers, "column_cache": cache, "updt_s": update,
            "data_s": data,
            "updates_per_s": 1 / update, "steps_per_s": 1 / step, "samples_per_s": cfg.batch_size / step,
            "step_over_update": step / update, "wall_s": wall}


def table(rows: list[dict]) -> str:
    lines = ["| policy | obs | workers | column cache | updt_s | data_s | updates/s | steps/s | samples/s "
             "| step / update | run wall s |",
             "| --- | --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    lines += [f"| {r['policy']} | {r['obs']} | {r['workers']} | {'on' if r['column_cache'] else 'off'} | "
              f"{r['updt_s']:.3f} | {r['data_s']:.3f} | "
              f"{r['updates_per_s']:.1f} | {r['steps_per_s']:.1f} | {r['samples_per_s']:.0f} | "
              f"{r['step_over_update']:.2f} | {r['wall_s']:.0f} |" for r in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> list[dict]:
    cfg = parse_cli(ThroughputConfig, argv)
    check_new_output_dir(cfg.output_dir)
    roots = {"state": cfg.state_root, "rgb": cfg.rgb_root}
    for obs_mode in cfg.obs_modes:
        if roots[obs_mode] is None:
            roots[obs_mode] = cfg.output_dir / "datasets" / obs_mode
            print(f"recording {cfg.n_episodes} scripted {obs_mode} episodes -> {roots[obs_mode]}", flush=True)
            record(obs_mode, roots[obs_mode], cfg.n_episodes)
    rows = []
    for obs_mode in cfg.obs_modes:
        for kind in cfg.policies:
            for workers in cfg.num_workers:
                for cache in cfg.column_cache:
                    print(f"lerobot-train {kind} on {obs_mode}, {workers} workers, column cache {cache}, "
                          f"{cfg.steps} steps", flush=True)
                    rows.append(run(cfg, kind, obs_mode, roots[obs_mode], workers, cache))
    md = (f"lerobot-train, batch {cfg.batch_size}, {os.cpu_count()} CPUs, timings averaged over steps "
          f"{cfg.warmup + 1}-{cfg.steps} (LeRobot's own updt_s / data_s):\n\n" + table(rows) + "\n")
    (cfg.output_dir / "results.md").write_text(md)
    setting = {"steps": cfg.steps, "warmup": cfg.warmup, "batch_size": cfg.batch_size}
    (cfg.output_dir / "results.json").write_text(json.dumps({"config": setting, "rows": rows}, indent=2))
    print("\n" + md)
    return rows


if __name__ == "__main__":
    main()
