"""Policy configs and processors as LeRobot saves and parses them: the config.json layout (draccus choice
"type", features and normalization modes by name), the CLI parser state `--policy.path` is resolved from,
a normalizer step's statistics, and the observation encoding of LeRobot's diffusion model."""

from __future__ import annotations

import json
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


def diffusion_global_conditioning(model: Any, batch: dict[str, Any]) -> Any:
    """What LeRobot's ``DiffusionModel`` conditions its denoiser on for an observation batch (its private
    ``_prepare_global_conditioning``; the encoding a policy computes once per observation): (B, G)."""
    return model._prepare_global_conditioning(batch)


def normalizer_stats(step: Any) -> dict[str, dict[str, Any]]:
    """The statistics of a `NormalizerProcessorStep`: its `stats`, or when it holds only tensors (loaded
    from a state dict) those, on the CPU, as {feature: {stat: tensor}}."""
    if step.stats:
        return {k: dict(v) for k, v in step.stats.items()}
    stats: dict[str, dict[str, Any]] = {}
    for flat_key, tensor in step.state_dict().items():  # "observation.state.mean" -> CPU tensor
        key, stat = flat_key.rsplit(".", 1)
        stats.setdefault(key, {})[stat] = tensor
    return stats


# What `read_policy_config` raises for a path that holds no readable policy config.
POLICY_CONFIG_ERRORS: tuple[type[Exception], ...] = (FileNotFoundError, OSError, ValueError)


def read_policy_config(path: str | Path) -> Any:
    """The `PreTrainedConfig` saved in a policy checkpoint (local 'pretrained_model' dir or Hub id); raises
    one of `POLICY_CONFIG_ERRORS` when there is none."""
    from lerobot.configs.policies import PreTrainedConfig

    return PreTrainedConfig.from_pretrained(path)


def policy_config_to_dict(cfg: Any) -> dict[str, Any]:
    """A policy config as the JSON-ready dict LeRobot saves, with its choice "type"."""
    import draccus

    from lerobot.configs.policies import PreTrainedConfig

    return draccus.encode(cfg, PreTrainedConfig)


def policy_config_from_dict(config: dict[str, Any]) -> Any:
    """The policy config of a `policy_config_to_dict` dict (its "type" must be registered)."""
    from huggingface_hub.constants import CONFIG_NAME

    from lerobot.configs.policies import PreTrainedConfig

    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / CONFIG_NAME).write_text(json.dumps(config))
        return PreTrainedConfig.from_pretrained(tmp)


def config_dict_features(config: dict[str, Any], name: str) -> dict[str, Any]:
    """The `PolicyFeature`s saved under `name` ("input_features" / "output_features") in a
    `policy_config_to_dict` dict ({} when absent)."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    saved = config.get(name) or {}
    return {k: PolicyFeature(type=FeatureType[v["type"]], shape=tuple(v["shape"])) for k, v in saved.items()}


def config_dict_normalization(config: dict[str, Any]) -> dict[str, Any]:
    """The {feature type: `NormalizationMode`} saved in a `policy_config_to_dict` dict ({} when absent)."""
    from lerobot.configs import NormalizationMode

    return {k: NormalizationMode(v) for k, v in (config.get("normalization_mapping") or {}).items()}


def policy_config_from_cli(field_name: str = "policy") -> Any:
    """The policy config named by `--<field>.path=...` (or by "path" under `field_name` in a
    `--config_path` file), with that file's other `field_name` values and then the `--<field>.<name>=...`
    flags applied, and `pretrained_path` set, as `lerobot-train` resolves it; None without a path. Reads
    LeRobot's CLI parser state (`sys.argv` and the parsed config file)."""
    from lerobot.configs import parser

    path = parser.get_path_arg(field_name)
    if not path:
        return None
    from lerobot.configs.policies import PreTrainedConfig

    overrides = parser.get_yaml_overrides(field_name) + (parser.get_cli_overrides(field_name) or [])
    cfg = PreTrainedConfig.from_pretrained(path, cli_overrides=overrides)
    cfg.pretrained_path = Path(path)
    return cfg


# LeRobot's parser keeps what a `--config_path` file said of `--<field>.path` in these module globals.
PARSER_FILE_STATE = ("_config_path_args", "_config_yaml_overrides")


@contextmanager
def fresh_parser_state() -> Iterator[None]:
    """LeRobot's CLI parser without what an earlier `--config_path` file left in it (so several configs can be
    parsed in one process, as the tests do); the earlier state is back afterwards."""
    from lerobot.configs import parser

    saved = {name: getattr(parser, name) for name in PARSER_FILE_STATE}
    try:
        for name in PARSER_FILE_STATE:
            setattr(parser, name, {})
        yield
    finally:
        for name, value in saved.items():
            setattr(parser, name, value)
