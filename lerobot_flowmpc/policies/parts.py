"""A loaded policy with the four processors around it, built as LeRobot's own entry points build them.

``lerobot-train`` / ``lerobot-eval`` wrap a policy in its pre/post processors (a checkpoint's own, moved to
the policy's device, or new ones from a dataset's statistics) and the env's processors; ``policy_parts``
does exactly that for a policy already made with ``make_policy``, for the online trainer and the evaluation.
"""

from __future__ import annotations

from typing import Any, NamedTuple

from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs import make_env_pre_post_processors
from lerobot.envs.configs import EnvConfig
from lerobot.policies import make_pre_post_processors
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.processor import PolicyProcessorPipeline


class PolicyParts(NamedTuple):
    """A policy and the four processors around it."""

    policy: PreTrainedPolicy
    preprocessor: PolicyProcessorPipeline  # env observation (LeRobot keys) -> normalized policy batch
    postprocessor: PolicyProcessorPipeline  # policy action -> unnormalized env action
    env_preprocessor: PolicyProcessorPipeline  # the env's own processors (make_env_pre_post_processors)
    env_postprocessor: PolicyProcessorPipeline


def policy_parts(
    policy: PreTrainedPolicy,
    policy_cfg: PreTrainedConfig,
    env_cfg: EnvConfig,
    dataset_stats: dict[str, Any] | None = None,
    preprocessor_overrides: dict[str, Any] | None = None,
) -> PolicyParts:
    """``policy`` (made from ``policy_cfg``) with its processors: the checkpoint's own when ``policy_cfg`` has
    a ``pretrained_path`` (the device step moved to the policy's device, then ``preprocessor_overrides``),
    else new ones from ``dataset_stats``; and the env's."""
    if policy_cfg.pretrained_path is not None:
        device = str(policy.config.device)
        overrides = {"device_processor": {"device": device}, **(preprocessor_overrides or {})}
        pre, post = make_pre_post_processors(
            policy_cfg=policy_cfg, pretrained_path=str(policy_cfg.pretrained_path),
            preprocessor_overrides=overrides,
        )
    else:
        pre, post = make_pre_post_processors(policy_cfg=policy_cfg, dataset_stats=dataset_stats)
    env_pre, env_post = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy_cfg)
    return PolicyParts(policy, pre, post, env_pre, env_post)
