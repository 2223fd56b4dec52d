"""The set-up of an online run: its dataset, the policy with its processors, and the optimizer.

``OnlineTrainer`` (``train_online``) calls these once when it is built; each checks what the user passed and
stops with a one-line error naming the option to fix.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies import make_policy

from lerobot_flowmpc.datasets import ENV_META_FILE, check_env_matches
from lerobot_flowmpc.envs.configuration_maniskill import ManiSkillEnvConfig
from lerobot_flowmpc.envs.matching import policy_env_mismatch
from lerobot_flowmpc.online.config import OnlineTrainConfig
from lerobot_flowmpc.policies.parts import PolicyParts, policy_parts


def check_dataset_root(root: str | Path | None) -> None:
    """SystemExit naming ``--dataset.root`` when it is given but holds no LeRobotDataset (LeRobot would
    otherwise try the Hub and fail with a connection error that names no folder)."""
    if root is None:
        return
    hint = ("pass the folder of a LeRobotDataset (written by flowmpc-collect or flowmpc-convert), or leave "
            "--dataset.root out to download --dataset.repo_id from the Hub")
    if not Path(root).is_dir():
        raise SystemExit(f"--dataset.root={root} does not exist: {hint}")
    if not (Path(root) / "meta" / "info.json").is_file():
        raise SystemExit(f"--dataset.root={root} holds no LeRobotDataset (no meta/info.json): {hint}")


def check_policy_type(cfg: OnlineTrainConfig) -> None:
    """SystemExit unless ``--policy`` is a FlowMPC policy (online training trains its world model)."""
    if cfg.policy is None:
        raise SystemExit("no policy: pass --policy.path=<FlowMPC checkpoint> or --policy.type=flowmpc ...")
    if cfg.policy.type != "flowmpc":  # e.g. --policy.path of the FM checkpoint itself
        raise SystemExit(
            f"--policy is a {cfg.policy.type!r} policy, but online training trains a FlowMPC world "
            "model: pass --policy.path=<flowmpc checkpoint>, or --policy.type=flowmpc "
            f"--policy.fm_policy_path=<this {cfg.policy.type} checkpoint>"
        )


def load_dataset(cfg: OnlineTrainConfig) -> LeRobotDataset:
    """The expert dataset the replay is preloaded from, checked against ``--env``."""
    check_dataset_root(cfg.dataset.root)
    dataset = LeRobotDataset(cfg.dataset.repo_id, root=cfg.dataset.root, revision=cfg.dataset.revision)
    if isinstance(cfg.env, ManiSkillEnvConfig) and (Path(dataset.root) / ENV_META_FILE).is_file():
        try:  # the replay mixes expert and online frames: both must come from the same env settings
            check_env_matches(dataset.meta, cfg.env)
        except ValueError as e:
            raise SystemExit(f"--dataset and --env disagree: {e}") from None
    return dataset


def build_policy(cfg: OnlineTrainConfig, dataset: LeRobotDataset) -> PolicyParts:
    """``make_policy`` and the processors as ``lerobot-train`` builds them (a checkpoint's own, or new ones
    from the dataset's stats); SystemExit when the policy's features do not fit ``--env``."""
    policy = make_policy(cfg=cfg.policy, ds_meta=dataset.meta)
    config = policy.config
    problem = policy_env_mismatch(config.input_features, config.output_features, cfg.env)
    if problem:
        raise SystemExit(f"--policy and --env disagree: {problem}")
    return policy_parts(policy, cfg.policy, cfg.env, dataset_stats=dataset.meta.stats)


def build_optimizer(cfg: OnlineTrainConfig, policy) -> tuple[Any, Any | None, float]:
    """(optimizer, scheduler or None, gradient-clip norm; 0: none) from the policy's presets, the schedule
    spanning the run's warm-up and online updates."""
    total_updates = int(math.ceil(cfg.utd_ratio * cfg.online_steps)) + cfg.warmup_updates
    preset = policy.config.get_optimizer_preset()
    optimizer = preset.build(policy.get_optim_params())
    sched_preset = policy.config.get_scheduler_preset()
    scheduler = None
    if cfg.use_lr_schedule and sched_preset is not None:
        scheduler = sched_preset.build(optimizer, max(1, total_updates))
    return optimizer, scheduler, float(getattr(preset, "grad_clip_norm", 0.0) or 0.0)
