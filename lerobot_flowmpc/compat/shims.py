"""Checks that every shim of `lerobot_flowmpc.compat` still finds, in the installed libraries, what it
reaches into (`shim_problems()`; the tests require it to be empty), so that a release that moves one fails
with its name rather than silently."""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any

from lerobot_flowmpc.compat.envs import ROLLOUT_EPISODE_LENGTH_ATTR
from lerobot_flowmpc.compat.versions import installed_version
from lerobot_flowmpc.compat.writer import STREAMING_ENCODER_METHODS, streaming_encoder_methods


def _code_names(func: Any) -> tuple[str, ...]:
    """Global and attribute names a function's own code uses."""
    func = getattr(func, "__func__", func)
    return inspect.unwrap(func).__code__.co_names


def _check_writer_embedding() -> str | None:
    from lerobot.datasets import dataset_writer

    if not callable(getattr(dataset_writer, "embed_images", None)):
        return "lerobot.datasets.dataset_writer.embed_images is gone"
    if "embed_images" not in _code_names(dataset_writer.DatasetWriter._save_episode_data):
        return "DatasetWriter._save_episode_data no longer calls embed_images"
    return None


def _check_fingerprint() -> str | None:
    from datasets import arrow_dataset
    from datasets.features import features

    if not callable(getattr(arrow_dataset, "generate_fingerprint", None)):
        return "datasets.arrow_dataset.generate_fingerprint is gone"
    if "generate_fingerprint" not in _code_names(arrow_dataset.Dataset.__init__):
        return "datasets.Dataset.__init__ no longer calls generate_fingerprint"
    if not callable(getattr(features, "require_storage_embed", None)):
        return "datasets.features.features.require_storage_embed is gone"
    return None


def _check_streaming_encoder() -> str | None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.datasets.video_utils import StreamingVideoEncoder

    build = inspect.getattr_static(LeRobotDataset, "_build_streaming_encoder", None)
    if not isinstance(build, staticmethod):
        return "LeRobotDataset._build_streaming_encoder is no longer a static method"
    params = tuple(inspect.signature(build.__func__).parameters)
    expected = ("fps", "rgb_encoder", "depth_encoder", "encoder_queue_maxsize", "encoder_threads")
    if params != expected:
        return f"LeRobotDataset._build_streaming_encoder takes {params}, not {expected}"
    for method in ("create", "resume"):
        if "_build_streaming_encoder" not in _code_names(getattr(LeRobotDataset, method)):
            return f"LeRobotDataset.{method} no longer calls _build_streaming_encoder"
    lerobot_methods = streaming_encoder_methods(StreamingVideoEncoder)
    if lerobot_methods != STREAMING_ENCODER_METHODS:
        return f"StreamingVideoEncoder's methods are {lerobot_methods}, not {STREAMING_ENCODER_METHODS}"
    from lerobot.datasets.dataset_writer import DatasetWriter

    if not callable(getattr(DatasetWriter, "cancel_pending_videos", None)):
        return "DatasetWriter.cancel_pending_videos is gone"
    return None


def _check_normalizer() -> str | None:
    from lerobot.processor import NormalizerProcessorStep

    if not callable(getattr(NormalizerProcessorStep, "state_dict", None)):
        return "NormalizerProcessorStep.state_dict is gone"
    return None


def _check_parser() -> str | None:
    from lerobot.configs import parser

    from lerobot_flowmpc.compat.policies import PARSER_FILE_STATE

    missing = [f for f in ("get_path_arg", "get_yaml_overrides", "get_cli_overrides")
               if not hasattr(parser, f)]
    missing += [f for f in PARSER_FILE_STATE if not isinstance(getattr(parser, f, None), dict)]
    return f"lerobot.configs.parser lacks {missing}" if missing else None


def _check_diffusion() -> str | None:
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionModel

    missing = [m for m in ("_prepare_global_conditioning", "conditional_sample")
               if not callable(getattr(DiffusionModel, m, None))]
    return f"lerobot's DiffusionModel lacks {missing}" if missing else None


def _check_rollout() -> str | None:
    from lerobot.scripts import lerobot_eval

    func = getattr(lerobot_eval, "rollout", None)
    if func is None:
        return "lerobot.scripts.lerobot_eval.rollout is gone"
    used = ("env", "policy", "env_preprocessor", "env_postprocessor", "preprocessor", "postprocessor",
            "seeds", "return_observations")  # fmt: skip
    missing = [p for p in used if p not in inspect.signature(func).parameters]
    if missing:
        return f"lerobot.scripts.lerobot_eval.rollout no longer takes {missing}"
    if ROLLOUT_EPISODE_LENGTH_ATTR not in inspect.unwrap(func).__code__.co_consts:
        return f"lerobot.scripts.lerobot_eval.rollout no longer reads {ROLLOUT_EPISODE_LENGTH_ATTR!r}"
    return None


def _check_maniskill() -> str | None:
    from mani_skill.envs.sapien_env import BaseEnv

    method = getattr(BaseEnv, "_get_obs_state_dict", None)
    if method is None:
        return "mani_skill.envs.sapien_env.BaseEnv._get_obs_state_dict is gone"
    if tuple(inspect.signature(method).parameters) != ("self", "info"):
        return "BaseEnv._get_obs_state_dict no longer takes (info)"
    return None


# (shim, library it reaches into, check returning None or what is missing)
SHIM_CHECKS: tuple[tuple[str, str, Callable[[], str | None]], ...] = (
    ("episode_write_shortcuts", "lerobot", _check_writer_embedding),
    ("episode_write_shortcuts", "datasets", _check_fingerprint),
    ("uses_streaming_encoder", "lerobot", _check_streaming_encoder),
    ("normalizer_stats", "lerobot", _check_normalizer),
    ("diffusion_global_conditioning", "lerobot", _check_diffusion),
    ("policy_config_from_cli", "lerobot", _check_parser),  # and fresh_parser_state
    ("rollout", "lerobot", _check_rollout),
    ("maniskill_state_dict", "mani-skill", _check_maniskill),
    ("column_cache", "lerobot", lambda: __import__("lerobot_flowmpc.compat.column_cache",
                                                   fromlist=["problem"]).problem()),
)


def shim_problems() -> list[str]:
    """One line per shim whose target the installed libraries no longer have where it is expected."""
    problems = []
    for shim, package, check in SHIM_CHECKS:
        if installed_version(package) is None:  # an optional library that is not installed: nothing to shim
            continue
        try:
            missing = check()
        except (ImportError, AttributeError) as err:
            missing = f"{type(err).__name__}: {err}"
        if missing:
            problems.append(
                f"compat.{shim}: {missing} in {package} {installed_version(package)}; update "
                "lerobot_flowmpc/compat/ for this release or install a supported one (compat.SUPPORTED)"
            )
    return problems
