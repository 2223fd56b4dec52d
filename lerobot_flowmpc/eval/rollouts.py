"""Evaluation library: load LeRobot policy checkpoints and roll them out with the paper's metrics.

Rollouts go through LeRobot's own ``lerobot.scripts.lerobot_eval.rollout`` (no second loop); its per-step
``success``/``done`` tensors give both anytime and end success (see ``metrics.episodes_from_rollout``).
Every variant runs on the same env seeds ``seed, seed + 1, ...``.

- ``Variant``: a checkpoint plus config overrides; ``load_policy`` builds it as ``lerobot-eval`` does
  (``policies.parts.PolicyParts``);
  ``check_variants``: every checkpoint loads and fits the env, checked before the first episode.
- ``evaluate_policy``: episodes of one loaded policy; ``evaluate_variants``: each variant on the same seeds;
  ``variant_result``: one variant's entry of its result.
- ``find_checkpoints``: the ``checkpoints/<step>`` of a ``lerobot-train`` output dir.
- ``parse_env_config``: an ``EnvConfig`` from ``--env.*`` arguments.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tqdm import tqdm

from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs import close_envs, make_env
from lerobot.envs.configs import EnvConfig
from lerobot.policies import make_policy
from lerobot.utils.constants import CHECKPOINTS_DIR, PRETRAINED_MODEL_DIR
from lerobot.utils.random_utils import set_seed

import lerobot_flowmpc  # noqa: F401  (registers --env.type=maniskill and the policy types)
from lerobot_flowmpc.cli_config import parse_cli
from lerobot_flowmpc.compat import rollout
from lerobot_flowmpc.envs.matching import policy_env_mismatch
from lerobot_flowmpc.eval.metrics import EpisodeResult, aggregate, episodes_from_rollout, episodes_to_json
from lerobot_flowmpc.paths import missing_path_message
from lerobot_flowmpc.policies.parts import PolicyParts, policy_parts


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
    return parse_cli(_EnvArgs, env_args).env


def load_policy_config(variant: Variant) -> PreTrainedConfig:
    """The checkpoint's policy config with the variant's overrides (``SystemExit``, one line, if none)."""
    try:
        policy_cfg = PreTrainedConfig.from_pretrained(variant.path, cli_overrides=list(variant.overrides))
    except (FileNotFoundError, OSError) as e:
        why = missing_path_message(variant.path, "folder") or type(e).__name__
        raise SystemExit(
            f"cannot load policy checkpoint ({why}): pass a pretrained_model folder holding config.json and "
            "model.safetensors, or a Hub id"
        ) from e
    policy_cfg.pretrained_path = Path(variant.path) if Path(variant.path).exists() else variant.path
    return policy_cfg


def check_variants(variants: list[Variant], env_cfg: EnvConfig) -> None:
    """Before any episode: every variant's checkpoint loads and fits the env (``SystemExit``, one line)."""
    for variant in variants:
        cfg = load_policy_config(variant)
        problem = policy_env_mismatch(cfg.input_features, cfg.output_features, env_cfg)
        if problem:
            raise SystemExit(f"{variant.label} ({variant.path}) does not fit the env: {problem}")


def load_policy(variant: Variant, env_cfg: EnvConfig, device: str | None = None) -> PolicyParts:
    """Policy + processors of ``variant``, exactly as ``lerobot-eval`` builds them."""
    policy_cfg = load_policy_config(variant)
    if device is not None:
        policy_cfg.device = device
    policy = make_policy(cfg=policy_cfg, env_cfg=env_cfg)
    policy.eval()
    return policy_parts(policy, policy_cfg, env_cfg,
                        preprocessor_overrides={"rename_observations_processor": {"rename_map": {}}})


def evaluate_policy(
    policy, preprocessor, postprocessor, env_pre, env_post, vec_env, n_episodes: int, start_seed: int,
    on_batch: Callable[[dict, list[int]], None] | None = None,
) -> list[EpisodeResult]:
    """``n_episodes`` episodes on seeds ``start_seed ..``, batched over ``vec_env.num_envs``.

    ``on_batch(rollout_data, seeds)`` is called after each batch, while ``vec_env`` still holds its episodes
    (e.g. to read per-step env records)."""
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
        if on_batch is not None:
            on_batch(data, seeds)
    return episodes[:n_episodes]


def variant_result(variant: Variant, episodes: list[EpisodeResult], eval_s: float) -> dict:
    """One variant's entry of ``evaluate_variants``: ``aggregate(episodes)`` plus the checkpoint, its
    overrides, the seconds spent and the per-episode results."""
    return {**aggregate(episodes), "path": variant.path, "overrides": list(variant.overrides),
            "eval_s": eval_s, "episodes": episodes_to_json(episodes)}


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
    check_variants(variants, env_cfg)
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
            results[variant.label] = agg = variant_result(variant, episodes, time.perf_counter() - t0)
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
