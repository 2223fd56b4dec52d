"""Pre/post processors of the flow_matching policy (LeRobot's default steps and step names)."""

from typing import Any

import torch

from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from .configuration_flow_matching import FlowMatchingConfig


def make_flow_matching_pre_post_processors(
    config: FlowMatchingConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Rename -> add batch dim -> device -> normalize (inputs and action); unnormalize -> cpu (outputs).

    Step names (``rename_observations_processor``, ``device_processor``, ``normalizer_processor``,
    ``unnormalizer_processor``) match LeRobot's, so lerobot-eval and ``--resume`` can override them.
    """
    return make_default_pre_post_processors(config, dataset_stats)
