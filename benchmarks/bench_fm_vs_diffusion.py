"""PickCube-v1 success of the FM CPU preset vs LeRobot's ``diffusion``, both trained the same way.

Both policies are trained with ``lerobot-train`` (subprocesses) on the same scripted-expert dataset with the
same steps, batch size, learning rate, warmup, seed, ``horizon``, ``n_obs_steps``, ``n_action_steps`` and
U-Net widths, then evaluated with ``flowmpc-eval`` on the same env seeds. Prints one markdown table: anytime
and end success with 95% Wilson intervals, training wall/CPU time and evaluation time.

LeRobot's ``diffusion`` refuses a dataset whose only input is ``observation.state`` ("You must provide at
least one image or the environment state among the inputs"). With ``obs_mode=state`` the supported way is
``privileged_state=True``: the dataset (and the eval env) then also carry ``observation.environment_state``,
which is the same flat ManiSkill state vector. ``diffusion`` is conditioned on both (the same information
twice); FM uses ``observation.state`` only (``use_env_state`` is off). Collecting with
``--collect_episodes=N`` records such a dataset; its states and actions are those of the plain dataset with
the same seed.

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

``--help`` lists the options (``FmVsDiffusionConfig``); ``--skip=[diffusion]`` (or ``[fm]``) leaves a policy
out. About 15-25 min of training per policy and a few minutes of evaluation per policy on a 2-core CPU.
"""

import json
import os
import sys
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

from lerobot_flowmpc.cli_config import parse_cli
from lerobot_flowmpc.compat import reports_errors
from lerobot_flowmpc.demo.pipeline import cpu_seconds
from lerobot_flowmpc.demo.processes import run_stage

CKPT = Path("checkpoints") / "last" / "pretrained_model"
ENV_STATE = "observation.environment_state"
# Fields of a reused FM checkpoint's config.json that must equal this run's settings.
FM_CHECKED = ("horizon", "n_obs_steps", "n_action_steps", "down_dims", "time_embed_dim",
              "num_inference_steps", "optimizer_lr", "scheduler_warmup_steps")
SKIPPABLE = ("fm", "diffusion")


@dataclass
class DatasetOptions:
    """The dataset both policies train on (lerobot-train's --dataset.repo_id / --dataset.root)."""

    # Repo id of the dataset.
    repo_id: str = "local/pickcube_state_priv"
    # Dataset with observation.state + observation.environment_state (see --collect_episodes).
    root: Path | None = None


@dataclass
class FmVsDiffusionConfig:
    """Train FM and LeRobot's diffusion the same way, evaluate both on the same seeds."""

    # New (or empty) folder for all outputs; required.
    output_dir: Path | None = None
    # The training dataset: --dataset.root=<existing dataset> (or --collect_episodes=N), --dataset.repo_id.
    dataset: DatasetOptions = field(default_factory=DatasetOptions)
    # Record this many scripted-expert episodes into <output_dir>/data first.
    collect_episodes: int = 0
    # First env seed of the recorded episodes.
    collect_seed: int = 0
    # Reuse this trained FM pretrained_model folder instead of training FM.
    fm_checkpoint: Path | None = None
    # Policies to leave out: fm and/or diffusion (e.g. --skip=[diffusion]).
    skip: list[str] = field(default_factory=list)
    # Training steps of each policy.
    steps: int = 2000
    # Training batch size.
    batch_size: int = 32
    # Learning rate.
    lr: float = 1e-3
    # Scheduler warmup steps.
    warmup: int = 100
    # Training seed.
    seed: int = 0
    # lerobot-train dataloader workers.
    num_workers: int = 1
    # Action chunk length.
    horizon: int = 16
    # Observation frames per sample.
    n_obs_steps: int = 2
    # Executed actions per chunk.
    n_action_steps: int = 4
    # U-Net widths (e.g. --down_dims=[32,64,128]).
    down_dims: tuple[int, ...] = (32, 64, 128)
    # FM time / diffusion step embedding width.
    time_embed_dim: int = 64
    # FM Euler steps.
    fm_inference_steps: int = 10
    # Env steps per eval episode.
    episode_length: int = 50
    # Eval episodes per policy (>= 100).
    n_episodes: int = 100
    # Parallel eval envs.
    eval_batch_size: int = 10
    # First eval env seed.
    eval_seed: int = 100_000

    @reports_errors
    def __post_init__(self) -> None:
        """One-line errors for bad options, before anything runs."""
        self.down_dims = tuple(int(d) for d in self.down_dims)
        out, root, ckpt = self.output_dir, self.dataset.root, self.fm_checkpoint
        if out is None:
            raise ValueError("no output folder: pass --output_dir=<new or empty folder>")
        for name in self.skip:
            if name not in SKIPPABLE:
                raise ValueError(f"skip={self.skip}: {name!r} is not one of {SKIPPABLE}; fix --skip")
        if self.n_episodes < 100:
            raise ValueError(f"n_episodes={self.n_episodes}: the benchmark needs >= 100 episodes per policy; "
                             "fix --n_episodes")
        for name in ("steps", "batch_size", "horizon", "n_obs_steps", "n_action_steps", "eval_batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)}: must be >= 1; fix --{name}")
        if self.n_action_steps > self.horizon:
            raise ValueError(f"n_action_steps={self.n_action_steps}: exceeds horizon={self.horizon}; "
                             "fix --n_action_steps or --horizon")
        if self.horizon % 2 ** len(self.down_dims):
            raise ValueError(f"horizon={self.horizon}: must be a multiple of "
                             f"2**len(down_dims)={2 ** len(self.down_dims)}; fix --horizon or --down_dims")
        if self.collect_episodes < 0:
            raise ValueError(f"collect_episodes={self.collect_episodes}: must be >= 0; "
                             "fix --collect_episodes")
        if self.collect_episodes and root is not None:
            raise ValueError(f"dataset.root={root} and collect_episodes={self.collect_episodes}: pass either "
                             "--dataset.root (existing dataset) or --collect_episodes (record one), not both")
        if not self.collect_episodes and root is None:
            raise ValueError("no dataset: pass --dataset.root=<dataset> or --collect_episodes=N")
        if set(self.skip) == set(SKIPPABLE):
            raise ValueError(f"skip={self.skip}: leaves nothing to run; fix --skip")
        if ckpt is not None and "fm" in self.skip:
            raise ValueError(f"fm_checkpoint={ckpt} with skip={self.skip}: they contradict each other; "
                             "drop --fm_checkpoint or fm from --skip")
        if ckpt is not None and not (ckpt / "config.json").is_file():
            raise ValueError(f"fm_checkpoint={ckpt}: has no config.json; pass a pretrained_model folder to "
                             "--fm_checkpoint")
        if out.exists() and any(out.iterdir()):
            raise ValueError(f"output_dir={out}: exists and is not empty; pass a new --output_dir")


def _run(cmd: list[str], log_path: Path) -> tuple[float, float]:
    """``run_stage`` (output in ``log_path``, its tail on failure), timed: returns (wall s, CPU s)."""
    t, c = time.perf_counter(), cpu_seconds()
    run_stage(cmd, log_path, quiet=True)
    wall, cpu = time.perf_counter() - t, cpu_seconds() - c
    print(f"  done in {wall:.0f}s wall, {cpu:.0f} CPU-s", flush=True)
    return wall, cpu


def policy_args(kind: str, a: FmVsDiffusionConfig) -> list[str]:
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


def train_cmd(kind: str, a: FmVsDiffusionConfig, out: Path) -> list[str]:
    """The full ``lerobot-train`` command for ``kind``; both policies share everything but the policy part."""
    return [sys.executable, "-m", "lerobot.scripts.lerobot_train", *policy_args(kind, a),
            f"--dataset.repo_id={a.dataset.repo_id}", f"--dataset.root={a.dataset.root}",
            f"--steps={a.steps}", f"--batch_size={a.batch_size}", f"--num_workers={a.num_workers}",
            f"--save_freq={a.steps}", f"--log_freq={max(1, a.steps // 20)}", "--wandb.enable=false",
            f"--seed={a.seed}", f"--output_dir={out}"]


def eval_cmd(ckpt: Path, label: str, a: FmVsDiffusionConfig, out: Path) -> list[str]:
    """``flowmpc-eval`` of one checkpoint; the env carries environment_state (diffusion needs it, FM
    ignores it)."""
    return [sys.executable, "-m", "lerobot_flowmpc.eval.cli", "--env.type=maniskill", "--env.obs_mode=state",
            f"--env.episode_length={a.episode_length}", "--env.sim_backend=cpu", "--env.render=false",
            "--env.privileged_state=true", f"--policy.path={ckpt}", f"--label={label}",
            f"--n_episodes={a.n_episodes}", f"--batch_size={a.eval_batch_size}", f"--seed={a.eval_seed}",
            f"--output_dir={out}"]


def collect_cmd(a: FmVsDiffusionConfig) -> list[str]:
    """Scripted-expert episodes with ``observation.state`` + ``observation.environment_state`` into
    ``a.dataset.root``."""
    script = Path(__file__).resolve().parents[1] / "datasets_scripts" / "collect_demos.py"
    return [sys.executable, str(script), f"--n_episodes={a.collect_episodes}", "--env.obs_mode=state",
            "--env.privileged_state=true", f"--env.episode_length={a.episode_length}",
            f"--seed={a.collect_seed}", f"--dataset.root={a.dataset.root}",
            f"--dataset.repo_id={a.dataset.repo_id}"]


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


def fm_mismatches(config: dict, a: FmVsDiffusionConfig) -> list[str]:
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


def fm_train_mismatches(train_config: dict, a: FmVsDiffusionConfig) -> list[str]:
    """Training settings (steps, batch, seed) of a reused FM checkpoint's ``train_config.json`` that
    differ."""
    want = {"steps": a.steps, "batch_size": a.batch_size, "seed": a.seed}
    return [f"{k}={train_config.get(k)!r} (this run: {v!r})" for k, v in want.items()
            if train_config.get(k) != v]


def _cell(r: dict) -> str:
    return f"{r['successes']}/{r['n']} [{r['ci_low']:.2f}, {r['ci_high']:.2f}]"


def table(rows: list[dict]) -> str:
    """Markdown table of the benchmark rows."""
    lines = ["| policy | episodes | end success [95% CI] | anytime success [95% CI] | train wall / CPU | "
             "eval wall / CPU |",
             "| --- | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        train = ("reused checkpoint" if r["train_s"] is None
                 else f"{r['train_s'] / 60:.1f} min / {r['train_cpu_s'] / 60:.1f} CPU-min")
        lines.append(f"| {r['label']} | {r['n_episodes']} | {_cell(r['end'])} | {_cell(r['anytime'])} | "
                     f"{train} | {r['eval_s'] / 60:.1f} min / {r['eval_cpu_s'] / 60:.1f} CPU-min |")
    return "\n".join(lines)


def summary_args(a: FmVsDiffusionConfig) -> dict[str, str]:
    """The options as ``summary.json`` records them, the dataset's as ``repo_id`` and ``root``."""
    out = {}
    for f in fields(a):
        if f.name == "dataset":
            out.update(repo_id=str(a.dataset.repo_id), root=str(a.dataset.root))
        else:
            out[f.name] = str(getattr(a, f.name))
    return out


def main(argv: list[str] | None = None) -> list[dict]:
    a = parse_cli(FmVsDiffusionConfig, argv)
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
        a.dataset.root = a.output_dir / "data"
        _run(collect_cmd(a), logs / "collect.log")
    check_dataset(dataset_features(a.dataset.root))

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
    (a.output_dir / "summary.json").write_text(json.dumps({"args": summary_args(a),
                                                           "cpu_count": os.cpu_count(), "rows": rows},
                                                          indent=2))
    print("\n" + md)
    return rows


if __name__ == "__main__":
    main()
