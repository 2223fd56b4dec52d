"""Every use of LeRobot, `datasets` and ManiSkill internals, and the versions they were written for.

What depends on how a release of these libraries is built inside (private functions and attributes,
module globals swapped while LeRobot writes, CLI parser state, the layout of saved policy configs) lives
here, behind named functions, so that an upgrade that moves one of them fails here, by name:

- `episode_write_shortcuts()`: swaps `lerobot.datasets.dataset_writer.embed_images` and
  `datasets.arrow_dataset.generate_fingerprint` while a `save_episode` runs (see `datasets/fast_writer.py`).
- `uses_streaming_encoder(build)`: a `LeRobotDataset` subclass's streaming video encoder, through LeRobot's
  private `LeRobotDataset._build_streaming_encoder`; `STREAMING_ENCODER_METHODS` is what LeRobot's writer
  calls on it.
- `cancel_pending_videos(dataset)`: through the `DatasetWriter` a write-mode dataset holds.
- `normalizer_stats(step)`: a `NormalizerProcessorStep`'s statistics, also when it only holds tensors.
- `read_policy_config`, `policy_config_to_dict`, `policy_config_from_dict`, `config_dict_features`,
  `config_dict_normalization`: policy configs as LeRobot saves them (a `config.json` with the draccus choice
  "type", features and normalization modes by name).
- `policy_config_from_cli()`: the `--policy.path` config with overrides, from LeRobot's CLI parser state.
- `rollout(...)`: LeRobot's evaluation loop, `lerobot.scripts.lerobot_eval.rollout`.
- `set_rollout_episode_length(env, steps)`: the private attribute `rollout` reads an episode's length from.
- `maniskill_state_dict(env)`: ManiSkill's private `BaseEnv._get_obs_state_dict`.

Importing this module checks the installed versions against `SUPPORTED` (`check_versions`): a version
outside the supported range raises `UnsupportedVersionError`, a newer patch release of a version pinned
exactly warns (`UntestedVersionWarning`); both in one line naming the package, the versions and the pin.
`shim_problems()` lists every internal that the installed libraries no longer have where this module
expects it (the tests require it to be empty). The libraries themselves are imported only where a function
needs them, so the check runs before any of them is loaded.
"""

from __future__ import annotations

import contextlib
import inspect
import json
import tempfile
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

from packaging.specifiers import SpecifierSet
from packaging.version import InvalidVersion, Version

# --------------------------------------------------------------------------------------------------- versions


@dataclass(frozen=True)
class SupportedVersion:
    """A library version range this package was written for, and the version its tests passed with."""

    package: str  # distribution name, as pip spells it
    specifier: str  # supported versions, e.g. ">=0.6.1,<0.7"
    tested: str  # the version the test suite passed with


SUPPORTED: tuple[SupportedVersion, ...] = (
    SupportedVersion("lerobot", ">=0.6.1,<0.7", "0.6.1"),
    SupportedVersion("datasets", ">=4.0,<5", "4.8.5"),
    SupportedVersion("mani-skill", "==3.0.1", "3.0.1"),
)


class UnsupportedVersionError(RuntimeError):
    """An installed library version this package does not support."""


class UntestedVersionWarning(UserWarning):
    """An installed patch release newer than the one this package was tested with."""


def installed_version(package: str) -> str | None:
    """The installed version of a distribution (None when it is not installed)."""
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def version_problem(supported: SupportedVersion, installed: str | None) -> tuple[bool, str] | None:
    """None when `installed` is supported; else (fatal, one-line message naming the fix).

    Not fatal (a warning) only for a newer patch release of the tested version outside the range, e.g.
    mani-skill 3.0.2 where 3.0.1 is pinned.
    """
    name, spec = supported.package, supported.specifier
    pin = f"pip install '{name}{spec}'"
    if installed is None:
        return True, f"{name} is not installed; lerobot_flowmpc needs {name}{spec}: {pin}"
    try:
        version = Version(installed)
    except InvalidVersion:
        version = None
    if version is not None and SpecifierSet(spec).contains(version, prereleases=True):
        return None
    tested = Version(supported.tested)
    if version is not None and version.release[:2] == tested.release[:2] and version > tested:
        return False, (
            f"{name} {installed} is installed, but lerobot_flowmpc was tested with {name} {supported.tested} "
            f"(supported: {name}{spec}); if something fails, pin the tested release: {pin}"
        )
    return True, (
        f"{name} {installed} is installed, but lerobot_flowmpc supports {name}{spec} (tested with "
        f"{supported.tested}); install a supported version: {pin}"
    )


def check_versions(installed: Callable[[str], str | None] | None = None) -> None:
    """Raise `UnsupportedVersionError` for the first unsupported library of `SUPPORTED`; warn for untested
    patch releases. `installed`: package -> version (default `installed_version`)."""
    installed = installed or installed_version
    for supported in SUPPORTED:
        problem = version_problem(supported, installed(supported.package))
        if problem is None:
            continue
        fatal, message = problem
        if fatal:
            raise UnsupportedVersionError(message)
        warnings.warn(message, UntestedVersionWarning, stacklevel=2)


check_versions()

# --------------------------------------------------------------------------------------------- dataset writer


@contextlib.contextmanager
def episode_write_shortcuts() -> Iterator[None]:
    """While active: LeRobot's writer skips `embed_images` for tables with no feature to embed (there the
    row-by-row `datasets` map returns the same table) and calls it as before otherwise; new
    `datasets.Dataset`s get a random fingerprint instead of a hash of their whole table (as `datasets` does
    itself when hashing fails). Both are module globals, swapped back on exit."""
    from datasets import arrow_dataset
    from datasets.features.features import require_storage_embed
    from datasets.fingerprint import generate_random_fingerprint

    from lerobot.datasets import dataset_writer

    embed_original = dataset_writer.embed_images
    fingerprint_original = arrow_dataset.generate_fingerprint

    def embed_images(dataset: Any) -> Any:
        if not any(require_storage_embed(ft) for ft in dataset.features.values()):
            return dataset
        return embed_original(dataset)

    def generate_fingerprint(dataset: Any) -> str:
        return generate_random_fingerprint()

    dataset_writer.embed_images = embed_images
    arrow_dataset.generate_fingerprint = generate_fingerprint
    try:
        yield
    finally:
        dataset_writer.embed_images = embed_original
        arrow_dataset.generate_fingerprint = fingerprint_original


# What LeRobot's `DatasetWriter` calls on a streaming video encoder: method -> parameter names. It starts
# an episode at its first frame (start_episode(video_keys=, temp_dir=, depth_video_keys=)), feeds every
# video frame, and takes {video_key: (mp4 path, stats or None)} from finish_episode (stats in 0..255 units
# for RGB cameras, as `lerobot.datasets.compute_stats` names them).
STREAMING_ENCODER_METHODS: dict[str, tuple[str, ...]] = {
    "start_episode": ("video_keys", "temp_dir", "depth_video_keys"),
    "feed_frame": ("video_key", "image"),
    "finish_episode": (),
    "cancel_episode": (),
    "close": (),
}


def streaming_encoder_methods(cls: type) -> dict[str, tuple[str, ...] | None]:
    """{method of `STREAMING_ENCODER_METHODS`: its parameter names after self (None: no such method)}."""
    out: dict[str, tuple[str, ...] | None] = {}
    for name in STREAMING_ENCODER_METHODS:
        method = getattr(cls, name, None)
        out[name] = None if method is None else tuple(inspect.signature(method).parameters)[1:]
    return out


def uses_streaming_encoder(build: Callable[..., Any]) -> Callable[[type], type]:
    """Class decorator for a `LeRobotDataset` subclass: with `streaming_encoding=True` its video encoder is
    `build(fps=, rgb_encoder=, queue_maxsize=, encoder_threads=)` (an object with the methods of
    `STREAMING_ENCODER_METHODS`) instead of LeRobot's `StreamingVideoEncoder`. LeRobot builds it in the
    private static method `_build_streaming_encoder` (from `create`, `resume` and `__init__`); its
    `depth_encoder` argument is not passed on (such an encoder refuses depth cameras at start_episode)."""

    def decorate(cls: type) -> type:
        def build_streaming_encoder(
            fps: int, rgb_encoder: Any, depth_encoder: Any, encoder_queue_maxsize: int, encoder_threads: int | None
        ) -> Any:
            return build(
                fps=fps, rgb_encoder=rgb_encoder, queue_maxsize=encoder_queue_maxsize,
                encoder_threads=encoder_threads,
            )  # fmt: skip

        cls._build_streaming_encoder = staticmethod(build_streaming_encoder)
        return cls

    return decorate


def cancel_pending_videos(dataset: Any) -> None:
    """Stop a write-mode dataset's streaming encoding of the episode in progress, without flushing it."""
    if dataset.writer is not None:
        dataset.writer.cancel_pending_videos()


# --------------------------------------------------------------------------------------------------- policies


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


# ------------------------------------------------------------------------------------------------- evaluation

# What LeRobot's `rollout` reads each env's episode length from (`env.call(...)`; gymnasium's TimeLimit
# name).
ROLLOUT_EPISODE_LENGTH_ATTR = "_max_episode_steps"


def rollout(*args: Any, **kwargs: Any) -> dict:
    """LeRobot's evaluation loop, `lerobot.scripts.lerobot_eval.rollout` (same arguments and result;
    imported on first call, since its module loads LeRobot's whole evaluation script)."""
    from lerobot.scripts.lerobot_eval import rollout as lerobot_rollout

    return lerobot_rollout(*args, **kwargs)


def set_rollout_episode_length(env: Any, steps: int) -> None:
    """Tell `rollout` that episodes of `env` (a single env or a vector env) last `steps` steps."""
    setattr(env, ROLLOUT_EPISODE_LENGTH_ATTR, steps)


# -------------------------------------------------------------------------------------------------- ManiSkill


def maniskill_state_dict(env: Any) -> dict:
    """A ManiSkill env's privileged state as the nested dict its flat "state" observation concatenates
    depth-first ({"agent": {...}, "extra": {...}}, tensors (N,) or (N, k)); `env` may be wrapped."""
    base = env.unwrapped
    return base._get_obs_state_dict(base.get_info())


# ------------------------------------------------------------------------------------------------ shim checks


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

    missing = [f for f in ("get_path_arg", "get_yaml_overrides", "get_cli_overrides") if not hasattr(parser, f)]
    return f"lerobot.configs.parser lacks {missing}" if missing else None


def _check_rollout() -> str | None:
    from lerobot.scripts import lerobot_eval

    func = getattr(lerobot_eval, "rollout", None)
    if func is None:
        return "lerobot.scripts.lerobot_eval.rollout is gone"
    used = ("env", "policy", "env_preprocessor", "env_postprocessor", "preprocessor", "postprocessor", "seeds",
            "return_observations")  # fmt: skip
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
    ("policy_config_from_cli", "lerobot", _check_parser),
    ("rollout", "lerobot", _check_rollout),
    ("maniskill_state_dict", "mani-skill", _check_maniskill),
)


def shim_problems() -> list[str]:
    """One line per shim whose target the installed libraries no longer have where it is expected."""
    problems = []
    for shim, package, check in SHIM_CHECKS:
        try:
            missing = check()
        except (ImportError, AttributeError) as err:
            missing = f"{type(err).__name__}: {err}"
        if missing:
            problems.append(
                f"compat.{shim}: {missing} in {package} {installed_version(package)}; update "
                "lerobot_flowmpc/compat.py for this release or install a supported one (compat.SUPPORTED)"
            )
    return problems
