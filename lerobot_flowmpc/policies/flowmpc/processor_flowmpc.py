"""Pre/post-processors of FlowMPC: LeRobot's default steps, normalized with the FM policy's own statistics.

The FM proposals must stay in the FM policy's training distribution, so FlowMPC normalizes observations and
actions with the statistics saved in the FM checkpoint's processor, not with those of the (possibly different)
dataset the world model trains on. Saved FlowMPC checkpoints carry these processors (self-contained).
"""

from __future__ import annotations

import logging
from typing import Any

import torch

from lerobot.processor import (
    NormalizerProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    make_default_pre_post_processors,
)
from lerobot.utils.constants import POLICY_PREPROCESSOR_DEFAULT_NAME

from lerobot_flowmpc import compat

from .configuration_flowmpc import FlowMPCConfig


def load_fm_normalizer_stats(fm_policy_path: str) -> dict[str, dict[str, Any]]:
    """The normalizer statistics saved with an FM checkpoint's preprocessor."""
    try:
        pre = PolicyProcessorPipeline.from_pretrained(
            fm_policy_path, config_filename=f"{POLICY_PREPROCESSOR_DEFAULT_NAME}.json"
        )
    except (FileNotFoundError, OSError, ValueError) as e:
        raise ValueError(
            f"cannot read the FM preprocessor in fm_policy_path={fm_policy_path!r} ({e}); FlowMPC reuses the "
            "FM policy's normalization, pass a full FM 'pretrained_model' checkpoint"
        ) from e
    for step in pre.steps:
        if isinstance(step, NormalizerProcessorStep):
            return compat.normalizer_stats(step)
    raise ValueError(f"the FM preprocessor in {fm_policy_path!r} has no normalizer step")


def make_flowmpc_pre_post_processors(
    config: FlowMPCConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Rename -> AddBatch -> Device -> Normalize / Unnormalize -> Device(cpu), with the FM's statistics.

    ``dataset_stats`` is ignored on purpose (see the module docstring).
    """
    if not config.fm_policy_path:
        raise ValueError(
            "FlowMPC processors take the FM policy's normalizer: set --policy.fm_policy_path "
            "(a saved FlowMPC "
            "checkpoint already carries its processors)"
        )
    stats = load_fm_normalizer_stats(config.fm_policy_path)
    if dataset_stats is not None:
        logging.info("FlowMPC: normalizing with the FM checkpoint's statistics, not the dataset's")
    return make_default_pre_post_processors(config, stats)
