"""``flowmpc-eval``: evaluate LeRobot policy checkpoints with the paper's metrics.

Rollouts go through LeRobot's own ``lerobot.scripts.lerobot_eval.rollout`` (no second loop); its per-step
``success``/``done`` tensors give both anytime and end success (see ``metrics.episodes_from_rollout``).
Every variant runs on the same env seeds ``seed, seed + 1, ...``.

Examples::

    flowmpc-eval --env.type=maniskill --env.task=PickCube-v1 --n_episodes=100 \\
        --policy.path=outputs/fm/checkpoints/last/pretrained_model --label=fm \\
        --policy.path=outputs/flowmpc/checkpoints/last/pretrained_model --label=flowmpc \\
        --modes=flowmpc,mppi,fm_only --output_dir=outputs/eval/cmp

    flowmpc-eval --env.type=maniskill --train_dir=outputs/fm --n_episodes=20   # curves over checkpoints

    flowmpc-eval --config_path=configs/eval_pickcube_cpu.json --policy.path=... --label=...   # JSON preset

Outputs in ``--output_dir`` (written to a temporary folder, then renamed): ``results.json`` (per-episode
and aggregated metrics), ``results.md`` (table), ``comparison.png`` and, with ``--train_dir``,
``curves.png`` + ``curves.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path

import draccus
import torch
from tqdm import tqdm

from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs import close_envs, make_env, make_env_pre_post_processors
from lerobot.envs.configs import EnvConfig
from lerobot.policies import make_policy, make_pre_post_processors
from lerobot.scripts.lerobot_eval import rollout
from lerobot.utils.constants import CHECKPOINTS_DIR, PRETRAINED_MODEL_DIR
from lerobot.utils.import_utils import register_third_party_plugins
from lerobot.utils.random_utils import set_seed

import lerobot_flowmpc  # noqa: F401  (registers --env.type=maniskill and the policy types)
from lerobot_flowmpc.atomic import atomic_dir
from lerobot_flowmpc.eval.metrics import (
    EpisodeResult,
    aggregate,
    episodes_from_rollout,
    episodes_to_json,
    markdown_table,
    paired_table,
)

logger = logging.getLogger(__name__)

PLANNER_MODES = ("flowmpc", "mppi", "fm_only", "rerank")


@dataclass
class Variant:
    """One thing to evaluate: a checkpoint plus config overrides."""

    label: str  # name in tables and plots
    path: str  # pretrained_model dir or Hub id
    overrides: list[str] = field(default_factory=list)  # draccus-style "--key=value" policy overrides


@dataclass
class _EnvArgs:
    env: EnvConfig  # parsed from the command line's --env.* arguments


def parse_env_config(env_args: list[str]) -> EnvConfig:
    """Build an ``EnvConfig`` from ``--env.type=... --env.<field>=...`` arguments with draccus."""
    if not any(a.startswith("--env.type") for a in env_args):
        env_args = ["--env.type=maniskill", *env_args]
    return draccus.parse(_EnvArgs, args=env_args).env


def load_policy(variant: Variant, env_cfg: EnvConfig, device: str | None = None):
    """Policy + pre/post processors of ``variant``, exactly as ``lerobot-eval`` builds them."""
    try:
        policy_cfg = PreTrainedConfig.from_pretrained(variant.path, cli_overrides=list(variant.overrides))
    except (FileNotFoundError, OSError) as e:
        raise SystemExit(
            f"cannot load policy checkpoint '{variant.path}' ({type(e).__name__}): pass a pretrained_model "
            "directory holding config.json and model.safetensors, or a Hub id"
        ) from e
    policy_cfg.pretrained_path = Path(variant.path) if Path(variant.path).exists() else variant.path
    if device is not None:
        policy_cfg.device = device
    policy = make_policy(cfg=policy_cfg, env_cfg=env_cfg)
    policy.eval()
    preprocessor, postprocessor = make_pre_post_processors(
        policy_cfg=policy_cfg,
        pretrained_path=str(policy_cfg.pretrained_path),
        preprocessor_overrides={
            "device_processor": {"device": str(policy.config.device)},
            "rename_observations_processor": {"rename_map": {}},
        },
    )
    env_pre, env_post = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy_cfg)
    return policy, preprocessor, postprocessor, env_pre, env_post


def evaluate_policy(
    policy, preprocessor, postprocessor, env_pre, env_post, vec_env, n_episodes: int, start_seed: int
) -> list[EpisodeResult]:
    """``n_episodes`` episodes on seeds ``start_seed ..``, batched over ``vec_env.num_envs``."""
    episodes: list[EpisodeResult] = []
    n_batches = -(-n_episodes // vec_env.num_envs)
    use_amp = bool(getattr(policy.config, "use_amp", False))
    device_type = torch.device(policy.config.device).type
    for b in range(n_batches):
        seeds = list(range(start_seed + b * vec_env.num_envs, start_seed + (b + 1) * vec_env.num_envs))
        with torch.no_grad(), torch.autocast(device_type=device_type) if use_amp else nullcontext():
            data = rollout(
                env=vec_env,
                policy=policy,
                env_preprocessor=env_pre,
                env_postprocessor=env_post,
                preprocessor=preprocessor,
                postprocessor=postprocessor,
                seeds=seeds,
            )
        episodes.extend(episodes_from_rollout(data, seeds))
    return episodes[:n_episodes]


def evaluate_variants(
    variants: list[Variant],
    env_cfg: EnvConfig,
    n_episodes: int,
    batch_size: int = 1,
    start_seed: int = 100_000,
    device: str | None = None,
    desc: str = "variants",
) -> dict[str, dict]:
    """Evaluate each variant on the same seeds; returns ``{label: aggregate + episodes + timing}``."""
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    labels = [v.label for v in variants]
    if len(set(labels)) != len(labels):
        raise ValueError(f"variant labels must be unique, got {labels}: pass one --label per --policy.path")
    envs = make_env(env_cfg, n_envs=min(batch_size, n_episodes))
    vec_envs = [env for group in envs.values() for env in group.values()]
    results: dict[str, dict] = {}
    try:
        for variant in tqdm(variants, desc=desc):
            set_seed(start_seed)
            t0 = time.perf_counter()
            policy, pre, post, env_pre, env_post = load_policy(variant, env_cfg, device)
            episodes: list[EpisodeResult] = []
            for vec_env in vec_envs:
                episodes += evaluate_policy(
                    policy, pre, post, env_pre, env_post, vec_env, n_episodes, start_seed
                )
            agg = aggregate(episodes)
            agg["path"] = variant.path
            agg["overrides"] = list(variant.overrides)
            agg["eval_s"] = time.perf_counter() - t0
            agg["episodes"] = episodes_to_json(episodes)
            results[variant.label] = agg
            tqdm.write(
                f"{variant.label}: end {100 * agg['end']['rate']:.1f}%  anytime "
                f"{100 * agg['anytime']['rate']:.1f}%  ({agg['n_episodes']} ep, {agg['eval_s']:.1f}s)"
            )
            del policy
    finally:
        close_envs(envs)
    return results


def find_checkpoints(train_dir: Path) -> list[tuple[int, Path]]:
    """``[(step, pretrained_model dir)]`` of a ``lerobot-train`` output dir, sorted by step."""
    ckpt_root = Path(train_dir) / CHECKPOINTS_DIR
    if not ckpt_root.is_dir():
        raise SystemExit(f"no '{CHECKPOINTS_DIR}/' folder in {train_dir}: pass a lerobot-train output_dir")
    found = []
    for d in ckpt_root.iterdir():
        if d.is_symlink() or not d.name.isdigit():
            continue
        if (d / PRETRAINED_MODEL_DIR / "config.json").is_file():
            found.append((int(d.name), d / PRETRAINED_MODEL_DIR))
    if not found:
        raise SystemExit(f"no checkpoints with {PRETRAINED_MODEL_DIR}/config.json under {ckpt_root}")
    return sorted(found)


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


def config_metadata(cfg) -> dict | str:
    try:
        return {"type": cfg.type, **draccus.encode(cfg)}
    except Exception:  # noqa: BLE001 - metadata only
        return repr(cfg)


def _strip(result: dict) -> dict:
    return {k: v for k, v in result.items() if k not in ("episodes", "seeds")}


def write_outputs(
    output_dir: Path, results: dict[str, dict], curves: dict[str, list[dict]] | None, meta: dict
) -> None:
    """Write results.json/.md and plots into a temp folder, then rename it to ``output_dir``."""
    output_dir = Path(output_dir)
    if output_dir.exists() and any(output_dir.iterdir()):
        raise SystemExit(f"output_dir {output_dir} exists and is not empty: pass a new --output_dir")
    with atomic_dir(output_dir) as tmp:
        seeds = meta.get("seeds")
        md = [f"Env seeds {seeds[0]}-{seeds[1]} (up to {meta.get('n_episodes')} episodes per policy: see "
              "the episodes column).\n"] if seeds else []
        if results:
            md.append(markdown_table(results))
            if len(results) > 1:
                md.append("\nPaired on the same seeds (exact two-sided sign test on discordant episodes):\n")
                md.append(paired_table(results, next(iter(results))))
            plot_comparison(results, tmp / "comparison.png")
        if curves:
            md.append("\nOver training checkpoints:\n")
            for name, points in curves.items():
                md.append(markdown_table({f"{name} @ {p['step']}": p for p in points}))
            plot_curves(curves, tmp / "curves.png")
            (tmp / "curves.json").write_text(
                json.dumps({n: [_strip(p) for p in pts] for n, pts in curves.items()}, indent=2)
            )
        (tmp / "results.md").write_text("\n".join(md))
        (tmp / "results.json").write_text(json.dumps({"meta": meta, "results": results}, indent=2))


# ---- --config_path: a JSON file holding the same settings as the flags -------------------------------
CONFIG_KEYS = {
    "env": "dict of --env.<field> values (type defaults to maniskill)",
    "policies": 'list of {"path": ..., "label": ...} (one --policy.path/--label pair each)',
    "policy_overrides": "dict of --policy.<field> values applied to every checkpoint",
    "modes": "list of FlowMPC planner modes",
    "train_dir": "list of lerobot-train output dirs (curves over checkpoints)",
    "n_episodes": "int",
    "batch_size": "int",
    "seed": "int",
    "device": "str or null",
    "output_dir": "str or null",
}
LIST_FLAGS = (("--policy.path", "--label"), ("--train_dir",))  # the command line's replace the file's


def _flag_value(value) -> str:
    """A JSON value as draccus reads it on the command line."""
    if isinstance(value, str):
        return value
    return json.dumps(value).replace(" ", "")  # true/false/null, numbers, [a,b] lists


def config_file_argv(path: str | Path) -> list[str]:
    """The flags a ``flowmpc-eval`` JSON config file stands for (keys: ``CONFIG_KEYS``)."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SystemExit(f"cannot read --config_path={path} ({e}): pass a JSON file such as "
                         "configs/eval_pickcube_cpu.json") from e
    if not isinstance(data, dict):
        raise SystemExit(f"--config_path={path} must hold a JSON object with keys from {sorted(CONFIG_KEYS)}")
    unknown = sorted(set(data) - set(CONFIG_KEYS))
    if unknown:
        raise SystemExit(f"--config_path={path}: unknown key(s) {unknown}; allowed: {sorted(CONFIG_KEYS)}")
    for key in ("env", "policy_overrides"):
        if not isinstance(data.get(key, {}), dict):
            raise SystemExit(f"--config_path={path}: '{key}' must be an object ({CONFIG_KEYS[key]})")
    for key in ("policies", "modes", "train_dir"):
        if not isinstance(data.get(key, []), list):
            raise SystemExit(f"--config_path={path}: '{key}' must be a list ({CONFIG_KEYS[key]})")
    argv = [f"--env.{k}={_flag_value(v)}" for k, v in data.get("env", {}).items()]
    policies = data.get("policies", [])
    if any(not isinstance(e, dict) or "path" not in e for e in policies):
        raise SystemExit(
            f"--config_path={path}: each 'policies' entry needs a \"path\" (and optionally a \"label\")"
        )
    labelled = ["label" in e for e in policies]
    if any(labelled) and not all(labelled):
        raise SystemExit(f"--config_path={path}: give every 'policies' entry a \"label\", or none")
    for entry in policies:
        argv.append(f"--policy.path={entry['path']}")
        if "label" in entry:
            argv.append(f"--label={entry['label']}")
    argv += [f"--policy.{k}={_flag_value(v)}" for k, v in data.get("policy_overrides", {}).items()]
    argv += [f"--train_dir={d}" for d in data.get("train_dir", [])]
    if data.get("modes"):
        argv.append("--modes=" + ",".join(data["modes"]))
    argv += [f"--{k}={data[k]}" for k in ("n_episodes", "batch_size", "seed", "device", "output_dir")
             if data.get(k) is not None]
    return argv


def expand_config_path(argv: list[str]) -> list[str]:
    """Replace ``--config_path=<file>`` by the file's flags; flags given beside it override the file's
    (scalars and --env.* by order, --policy.path/--label and --train_dir lists by replacement)."""
    cli, path = [], None
    it = iter(argv)
    for a in it:
        if a.startswith("--config_path="):
            path = a.split("=", 1)[1]
        elif a == "--config_path":
            path = next(it, None)
            if path is None:
                raise SystemExit("--config_path needs a value: --config_path=<file>.json")
        else:
            cli.append(a)
    if path is None:
        return cli
    file_argv = config_file_argv(path)
    for group in LIST_FLAGS:
        if any(a == f or a.startswith(f + "=") for a in cli for f in group):
            file_argv = [a for a in file_argv if not any(a.startswith(f + "=") for f in group)]
    return file_argv + cli


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="flowmpc-eval",
        description="Evaluate LeRobot policy checkpoints with anytime/end success and 95%% Wilson CIs. "
        "Unrecognised --env.<field>=... arguments configure the env (default --env.type=maniskill); "
        "--policy.<field>=... arguments override every checkpoint's config.",
    )
    p.add_argument("--config_path", default=None,
                   help="JSON file with these settings (keys: " + ", ".join(CONFIG_KEYS) + "); "
                   "flags given beside it override it (see configs/README.md)")
    p.add_argument("--policy.path", dest="paths", action="append", default=[],
                   help="checkpoint (pretrained_model dir or Hub id); repeat to compare several")
    p.add_argument("--label", dest="labels", action="append", default=[],
                   help="name of the matching --policy.path in tables (default: derived from the path)")
    p.add_argument("--modes", default="",
                   help=f"comma list of FlowMPC planner modes {PLANNER_MODES}: each flowmpc checkpoint is "
                   "evaluated once per mode (--policy.mode=<mode>)")
    p.add_argument("--train_dir", action="append", default=[],
                   help="lerobot-train output dir: evaluate every checkpoints/<step> and draw curves.png")
    p.add_argument("--n_episodes", type=int, default=50, help="episodes per checkpoint")
    p.add_argument("--batch_size", type=int, default=1, help="parallel envs per rollout")
    p.add_argument("--seed", type=int, default=100_000,
                   help="first env seed (episode i uses seed + i); the default keeps evaluation disjoint from "
                   "demonstration (0+) and online collection (1000+ / 10000+) seeds")
    p.add_argument("--device", default=None, help="policy device (default: the checkpoint's)")
    p.add_argument("--output_dir", type=Path, default=None, help="where results go (must be new or empty)")
    return p


def _default_label(path: str) -> str:
    parts = Path(path).parts
    if len(parts) >= 3 and parts[-1] == PRETRAINED_MODEL_DIR:
        return f"{parts[-4] if len(parts) >= 4 else parts[-3]}@{parts[-2]}"
    return Path(path).name or path


def build_variants(
    paths: list[str], labels: list[str], modes: list[str], overrides: list[str]
) -> list[Variant]:
    """One variant per checkpoint, or per (flowmpc checkpoint, planner mode) when ``modes`` is given."""
    if labels and len(labels) != len(paths):
        raise SystemExit(
            f"got {len(labels)} --label for {len(paths)} --policy.path: give one per path or none"
        )
    bad = [m for m in modes if m not in PLANNER_MODES]
    if bad:
        raise SystemExit(f"unknown planner mode(s) {bad}: choose from {PLANNER_MODES}")
    variants = []
    for i, path in enumerate(paths):
        label = labels[i] if labels else _default_label(path)
        ptype = None
        try:
            ptype = PreTrainedConfig.from_pretrained(path).type
        except Exception:  # noqa: BLE001 - reported properly when the variant is loaded
            pass
        if modes and ptype == "flowmpc":
            variants += [Variant(f"{label}:{m}", path, [*overrides, f"--mode={m}"]) for m in modes]
        else:
            if modes:
                print(f"note: {label} is a {ptype} checkpoint, not flowmpc: evaluated once, without --modes")
            variants.append(Variant(label, path, list(overrides)))
    return variants


def parse_args(argv: list[str] | None = None) -> tuple[argparse.Namespace, EnvConfig, list[str]]:
    """Command line (``--config_path`` expanded) -> (flags, env config, ``--<field>`` policy overrides)."""
    argv = expand_config_path(list(sys.argv[1:] if argv is None else argv))
    args, rest = build_parser().parse_known_args(argv)
    env_args = [a for a in rest if a.startswith("--env.")]
    policy_overrides = ["--" + a[len("--policy."):] for a in rest if a.startswith("--policy.")]
    unknown = [a for a in rest if a not in env_args and not a.startswith("--policy.")]
    if unknown:
        raise SystemExit(f"unrecognised arguments {unknown}: see flowmpc-eval --help")
    if args.n_episodes < 1:
        raise SystemExit(f"--n_episodes must be >= 1, got {args.n_episodes}")
    return args, parse_env_config(env_args), policy_overrides


def main(argv: list[str] | None = None) -> dict:
    logging.basicConfig(level=logging.WARNING)
    register_third_party_plugins()
    args, env_cfg, policy_overrides = parse_args(argv)
    if not args.paths and not args.train_dir:
        raise SystemExit("nothing to evaluate: pass --policy.path=<checkpoint> (repeatable) or --train_dir")
    modes = [m for m in args.modes.split(",") if m]
    output_dir = args.output_dir or Path("outputs/eval") / time.strftime("%Y-%m-%d/%H-%M-%S_flowmpc_eval")
    if output_dir.exists() and any(output_dir.iterdir()):
        raise SystemExit(f"output_dir {output_dir} exists and is not empty: pass a new --output_dir")

    common = dict(env_cfg=env_cfg, n_episodes=args.n_episodes, batch_size=args.batch_size,
                  start_seed=args.seed, device=args.device)
    variants = build_variants(args.paths, args.labels, modes, policy_overrides)
    results = evaluate_variants(variants, **common) if variants else {}
    curves: dict[str, list[dict]] = {}
    for train_dir in args.train_dir:
        ckpts = find_checkpoints(Path(train_dir))
        name = Path(train_dir).name
        ckpt_variants = [Variant(f"{name}@{step}", str(p), list(policy_overrides)) for step, p in ckpts]
        res = evaluate_variants(ckpt_variants, desc=f"checkpoints of {name}", **common)
        pairs = zip(ckpts, ckpt_variants, strict=True)
        curves[name] = [{"step": step, **res[v.label]} for (step, _), v in pairs]
    meta = {
        "env": config_metadata(env_cfg),
        "n_episodes": args.n_episodes,
        "seeds": [args.seed, args.seed + args.n_episodes - 1],
        "confidence": 0.95,
        "interval": "wilson",
        "argv": list(argv) if argv is not None else sys.argv[1:],
    }
    write_outputs(output_dir, results, curves, meta)
    if results:
        print(markdown_table(results))
    print(f"results written to {output_dir}")
    return {"results": results, "curves": curves, "output_dir": str(output_dir)}


def cli() -> None:
    main()


if __name__ == "__main__":
    cli()
