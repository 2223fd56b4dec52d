"""PickCube-v1 success of the FM CPU preset vs LeRobot's ``diffusion``, both trained the same way.

Both policies are trained with ``lerobot-train`` (subprocesses) on the same scripted-expert dataset with the
same steps, batch size, learning rate, warmup, seed, ``horizon``, ``n_obs_steps``, ``n_action_steps`` and
U-Net widths, then evaluated with ``flowmpc-eval`` on the same env seeds. Prints one markdown table: anytime
and end success with 95% Wilson intervals, training wall/CPU time and evaluation time.

LeRobot's ``diffusion`` refuses a dataset whose only input is ``observation.state`` ("You must provide at
least one image or the environment state among the inputs"). With ``obs_mode=state`` the supported way is
``privileged_state=True``: the dataset (and the eval env) then also carry ``observation.environment_state``,
which is the same flat ManiSkill state vector. ``diffusion`` is conditioned on both (the same information
twice); FM uses ``observation.state`` only (``use_env_state`` is off). Collecting with ``--collect_episodes``
records such a dataset; its states and actions are those of the plain dataset with the same seed.

Settings aligned on diffusion (everything else is LeRobot's default: DDPM, 100 train timesteps,
``num_inference_steps`` = 100, epsilon prediction): ``diffusion_step_embed_dim`` = FM ``time_embed_dim``,
``drop_n_last_frames`` = 0 (as FM: both sample every frame), and MIN_MAX normalisation of
``observation.environment_state`` (diffusion's default mapping has no ENV entry, so it would stay raw).

    python benchmarks/bench_fm_vs_diffusion.py --collect_episodes=60 \\
        --output_dir=outputs/bench_fm_vs_diffusion
    python benchmarks/bench_fm_vs_diffusion.py --dataset.repo_id=local/pickcube_priv \\
        --dataset.root=outputs/datasets/pickcube_priv \\
        --fm_checkpoint=outputs/fm/checkpoints/last/pretrained_model \\
        --output_dir=outputs/bench_fm_vs_diffusion

About 15-25 min of training per policy and a few minutes of evaluation per policy on a 2-core CPU.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

CKPT = Path("checkpoints") / "last" / "pretrained_model"
ENV_STATE = "observation.environment_state"
# Fields of a reused FM checkpoint's config.json that must equal this run's settings.
FM_CHECKED = ("horizon", "n_obs_steps", "n_action_steps", "down_dims", "time_embed_dim",
              "num_inference_steps", "optimizer_lr", "scheduler_warmup_steps")


def _cpu_seconds() -> float:
    """CPU time of this process plus its finished subprocesses."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _run(cmd: list[str], log_path: Path) -> tuple[float, float]:
    """Run ``cmd`` with its output in ``log_path``; returns (wall s, CPU s). Exits on failure."""
    env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    shown = cmd[1:] if cmd[0] == sys.executable else cmd
    print("$ " + " ".join(shown), flush=True)
    t, c = time.perf_counter(), _cpu_seconds()
    with open(log_path, "w") as log:
        rc = subprocess.run(cmd, check=False, stdout=log, stderr=subprocess.STDOUT, env=env).returncode
    wall, cpu = time.perf_counter() - t, _cpu_seconds() - c
    if rc != 0:
        tail = log_path.read_text().splitlines()[-30:]
        sys.stdout.write("\n".join(tail) + "\n")
        raise SystemExit(f"failed (exit {rc}): {' '.join(shown[:3])} ... see {log_path}")
    print(f"  done in {wall:.0f}s wall, {cpu:.0f} CPU-s", flush=True)
    return wall, cpu


def policy_args(kind: str, a: argparse.Namespace) -> list[str]:
    """``--policy.*`` arguments of ``lerobot-train`` for ``kind`` in {"flow_matching", "diffusion"}."""
    dims = ",".join(map(str, a.down_dims))
    shared = [f"--policy.type={kind}", "--policy.device=cpu", "--policy.push_to_hub=false",
              f"--policy.horizon={a.horizon}", f"--policy.n_obs_steps={a.n_obs_steps}",
              f"--policy.n_action_steps={a.n_action_steps}", f"--policy.down_dims=[{dims}]",
              f"--policy.optimizer_lr={a.lr}", f"--policy.scheduler_warmup_steps={a.warmup}"]
    if kind == "flow_matching":
        return shared + [f"--policy.time_embed_dim={a.time_embed_dim}",
                         f"--policy.num_inference_steps={a.fm_inference_steps}"]
    if kind == "diffusion":
        norm = '{"VISUAL":"MEAN_STD","STATE":"MIN_MAX","ENV":"MIN_MAX","ACTION":"MIN_MAX"}'
        return shared + [f"--policy.diffusion_step_embed_dim={a.time_embed_dim}",
                         "--policy.drop_n_last_frames=0", f"--policy.normalization_mapping={norm}"]
    raise ValueError(f"unknown policy kind {kind!r}: use flow_matching or diffusion")


def train_cmd(kind: str, a: argparse.Namespace, out: Path) -> list[str]:
    """The full ``lerobot-train`` command for ``kind``; both policies share everything but the policy part."""
    return [sys.executable, "-m", "lerobot.scripts.lerobot_train", *policy_args(kind, a),
            f"--dataset.repo_id={a.repo_id}", f"--dataset.root={a.root}", f"--steps={a.steps}",
            f"--batch_size={a.batch_size}", f"--num_workers={a.num_workers}", f"--save_freq={a.steps}",
            f"--log_freq={max(1, a.steps // 20)}", "--wandb.enable=false", f"--seed={a.seed}",
            f"--output_dir={out}"]


def eval_cmd(ckpt: Path, label: str, a: argparse.Namespace, out: Path) -> list[str]:
    """``flowmpc-eval`` of one checkpoint; the env carries environment_state (diffusion needs it, FM
    ignores it)."""
    return [sys.executable, "-m", "lerobot_flowmpc.eval.cli", "--env.type=maniskill", "--env.obs_mode=state",
            f"--env.episode_length={a.episode_length}", "--env.sim_backend=cpu", "--env.render=false",
            "--env.privileged_state=true", f"--policy.path={ckpt}", f"--label={label}",
            f"--n_episodes={a.n_episodes}", f"--batch_size={a.eval_batch}", f"--seed={a.eval_seed}",
            f"--output_dir={out}"]


def collect_cmd(a: argparse.Namespace) -> list[str]:
    """Scripted-expert episodes with ``observation.state`` + ``observation.environment_state`` into
    ``a.root``."""
    script = Path(__file__).resolve().parents[1] / "datasets_scripts" / "collect_demos.py"
    return [sys.executable, str(script), f"--n_episodes={a.collect_episodes}", "--env.obs_mode=state",
            "--env.privileged_state=true", f"--env.episode_length={a.episode_length}",
            f"--seed={a.collect_seed}", f"--dataset.root={a.root}", f"--dataset.repo_id={a.repo_id}"]


def dataset_features(root: Path) -> dict:
    """Feature dict of the LeRobotDataset at ``root`` (from meta/info.json)."""
    info = root / "meta" / "info.json"
    if not info.is_file():
        raise SystemExit(f"no LeRobotDataset at {root} (missing meta/info.json): pass --dataset.root of one, "
                         "or --collect_episodes=N to record one")
    return json.loads(info.read_text())["features"]


def check_dataset(features: dict) -> None:
    """Diffusion needs an image or ``observation.environment_state`` besides ``observation.state``."""
    if "observation.state" not in features:
        raise SystemExit("dataset has no observation.state: record it with obs_mode=state")
    if ENV_STATE not in features and not any(k.startswith("observation.images.") for k in features):
        raise SystemExit(f"dataset has no {ENV_STATE} (LeRobot's diffusion needs it or an image): "
                         "record it with privileged_state=True, e.g. --collect_episodes=60")


def fm_mismatches(config: dict, a: argparse.Namespace) -> list[str]:
    """Settings of a reused FM checkpoint's ``config.json`` that differ from this run's (empty: all agree)."""
    want = {"horizon": a.horizon, "n_obs_steps": a.n_obs_steps, "n_action_steps": a.n_action_steps,
            "down_dims": list(a.down_dims), "time_embed_dim": a.time_embed_dim,
            "num_inference_steps": a.fm_inference_steps, "optimizer_lr": a.lr,
            "scheduler_warmup_steps": a.warmup}
    bad = [f"{k}={config.get(k)!r} (this run: {want[k]!r})" for k in FM_CHECKED
           if (list(config[k]) if isinstance(config.get(k), list | tuple) else config.get(k)) != want[k]]
    if config.get("type") != "flow_matching":
        bad.insert(0, f"type={config.get('type')!r} (expected 'flow_matching')")
    return bad


def fm_train_mismatches(train_config: dict, a: argparse.Namespace) -> list[str]:
    """Training settings (steps, batch, seed) of a reused FM checkpoint's ``train_config.json`` that
    differ."""
    want = {"steps": a.steps, "batch_size": a.batch_size, "seed": a.seed}
    return [f"{k}={train_config.get(k)!r} (this run: {v!r})" for k, v in want.items()
            if train_config.get(k) != v]


def _cell(r: dict) -> str:
    return f"{r['successes']}/{r['n']} [{r['ci_low']:.2f}, {r['ci_high']:.2f}]"


def table(rows: list[dict]) -> str:
    """Markdown table of the benchmark rows."""
    lines = ["| policy | episodes | anytime success [95% CI] | end success [95% CI] | train wall / CPU | "
             "eval wall / CPU |",
             "| --- | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        train = ("reused checkpoint" if r["train_s"] is None
                 else f"{r['train_s'] / 60:.1f} min / {r['train_cpu_s'] / 60:.1f} CPU-min")
        lines.append(f"| {r['label']} | {r['n_episodes']} | {_cell(r['anytime'])} | {_cell(r['end'])} | "
                     f"{train} | {r['eval_s'] / 60:.1f} min / {r['eval_cpu_s'] / 60:.1f} CPU-min |")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--output_dir", type=Path, required=True, help="new (or empty) folder for all outputs")
    p.add_argument("--dataset.repo_id", dest="repo_id", default="local/pickcube_state_priv")
    p.add_argument("--dataset.root", dest="root", type=Path, default=None,
                   help="dataset with observation.state + observation.environment_state "
                        "(see --collect_episodes)")
    p.add_argument("--collect_episodes", type=int, default=0,
                   help="record this many scripted-expert episodes into <output_dir>/data first")
    p.add_argument("--collect_seed", type=int, default=0, help="first env seed of the recorded episodes")
    p.add_argument("--fm_checkpoint", type=Path, default=None,
                   help="reuse this trained FM pretrained_model folder instead of training FM")
    p.add_argument("--skip", choices=("fm", "diffusion"), action="append", default=[],
                   help="leave a policy out")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--batch_size", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--warmup", type=int, default=100, help="scheduler warmup steps")
    p.add_argument("--seed", type=int, default=0, help="training seed")
    p.add_argument("--num_workers", type=int, default=1)
    p.add_argument("--horizon", type=int, default=16)
    p.add_argument("--n_obs_steps", type=int, default=2)
    p.add_argument("--n_action_steps", type=int, default=4)
    p.add_argument("--down_dims", type=lambda s: tuple(int(v) for v in s.strip("[]()").split(",")),
                   default=(32, 64, 128), help="U-Net widths, e.g. 32,64,128")
    p.add_argument("--time_embed_dim", type=int, default=64, help="FM time / diffusion step embedding width")
    p.add_argument("--fm_inference_steps", type=int, default=10, help="FM Euler steps")
    p.add_argument("--episode_length", type=int, default=50)
    p.add_argument("--n_episodes", type=int, default=100, help="eval episodes per policy (>= 100)")
    p.add_argument("--eval_batch", type=int, default=10, help="parallel eval envs")
    p.add_argument("--eval_seed", type=int, default=100_000, help="first eval env seed")
    return p


def validate(a: argparse.Namespace) -> None:
    """One-line errors for bad arguments, before anything runs."""
    if a.n_episodes < 100:
        raise SystemExit(f"--n_episodes must be >= 100 for this benchmark, got {a.n_episodes}")
    for name in ("steps", "batch_size", "horizon", "n_obs_steps", "n_action_steps", "eval_batch"):
        if getattr(a, name) < 1:
            raise SystemExit(f"--{name} must be >= 1, got {getattr(a, name)}")
    if a.n_action_steps > a.horizon:
        raise SystemExit(f"--n_action_steps={a.n_action_steps} exceeds --horizon={a.horizon}")
    if a.horizon % 2 ** len(a.down_dims):
        raise SystemExit(f"--horizon={a.horizon} must be a multiple of "
                         f"2**len(down_dims)={2 ** len(a.down_dims)}")
    if a.collect_episodes < 0:
        raise SystemExit(f"--collect_episodes must be >= 0, got {a.collect_episodes}")
    if a.collect_episodes and a.root is not None:
        raise SystemExit("pass either --dataset.root (existing dataset) or --collect_episodes (record one), "
                         "not both")
    if not a.collect_episodes and a.root is None:
        raise SystemExit("no dataset: pass --dataset.root=<dataset> or --collect_episodes=N")
    if set(a.skip) == {"fm", "diffusion"}:
        raise SystemExit("--skip leaves nothing to run")
    if a.fm_checkpoint is not None and "fm" in a.skip:
        raise SystemExit("--fm_checkpoint and --skip=fm contradict each other")
    if a.fm_checkpoint is not None and not (a.fm_checkpoint / "config.json").is_file():
        raise SystemExit(f"--fm_checkpoint {a.fm_checkpoint} has no config.json: "
                         "pass a pretrained_model folder")
    if a.output_dir.exists() and any(a.output_dir.iterdir()):
        raise SystemExit(f"output folder {a.output_dir} exists and is not empty: pass a new --output_dir")


def main(argv: list[str] | None = None) -> list[dict]:
    a = build_parser().parse_args(argv)
    validate(a)
    if a.fm_checkpoint is not None:
        bad = fm_mismatches(json.loads((a.fm_checkpoint / "config.json").read_text()), a)
        train_cfg = a.fm_checkpoint / "train_config.json"
        if train_cfg.is_file():
            bad += fm_train_mismatches(json.loads(train_cfg.read_text()), a)
        if bad:
            raise SystemExit(f"--fm_checkpoint was not trained like this run: {'; '.join(bad)}")
    a.output_dir.mkdir(parents=True, exist_ok=True)
    logs = a.output_dir / "logs"
    logs.mkdir()
    if a.collect_episodes:
        a.root = a.output_dir / "data"
        _run(collect_cmd(a), logs / "collect.log")
    check_dataset(dataset_features(a.root))

    rows: list[dict] = []
    for label, kind in (("FM", "flow_matching"), ("diffusion", "diffusion")):
        if ("fm" if kind == "flow_matching" else "diffusion") in a.skip:
            continue
        if kind == "flow_matching" and a.fm_checkpoint is not None:
            ckpt, train_s, train_cpu = a.fm_checkpoint, None, None
            print(f"[{label}] reusing {ckpt}", flush=True)
        else:
            print(f"[{label}] lerobot-train ({a.steps} steps x {a.batch_size})", flush=True)
            train_s, train_cpu = _run(train_cmd(kind, a, a.output_dir / kind), logs / f"{kind}_train.log")
            ckpt = a.output_dir / kind / CKPT
        print(f"[{label}] flowmpc-eval ({a.n_episodes} episodes, seeds {a.eval_seed}+)", flush=True)
        eval_dir = a.output_dir / f"eval_{kind}"
        eval_s, eval_cpu = _run(eval_cmd(ckpt, label, a, eval_dir), logs / f"{kind}_eval.log")
        res = json.loads((eval_dir / "results.json").read_text())["results"][label]
        rows.append({"label": label, "checkpoint": str(ckpt), "n_episodes": res["n_episodes"],
                     "anytime": res["anytime"], "end": res["end"], "train_s": train_s,
                     "train_cpu_s": train_cpu, "eval_s": eval_s, "eval_cpu_s": eval_cpu})
    md = table(rows)
    (a.output_dir / "results.md").write_text(md + "\n")
    (a.output_dir / "summary.json").write_text(json.dumps({"args": {k: str(v) for k, v in vars(a).items()},
                                                           "cpu_count": os.cpu_count(), "rows": rows},
                                                          indent=2))
    print("\n" + md)
    return rows


if __name__ == "__main__":
    main()
