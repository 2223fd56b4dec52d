"""Every use of LeRobot, `datasets` and ManiSkill internals, and the versions they were written for.

What depends on how a release of these libraries is built inside (private functions and attributes,
module globals swapped while LeRobot writes, CLI parser state, the layout of saved policy configs) lives
here, behind named functions, so that an upgrade that moves one of them fails here, by name:

- `versions`: `SUPPORTED` (lerobot >=0.6.1,<0.7, datasets >=4.0,<5, mani-skill ==3.0.1 if installed), checked
  on import (`check_versions`): outside a range `UnsupportedVersionError`, a newer patch release of the tested
  version `UntestedVersionWarning`, each one line naming the package, the versions and the pin.
- `writer`: `episode_write_shortcuts()` swaps `lerobot.datasets.dataset_writer.embed_images` and
  `datasets.arrow_dataset.generate_fingerprint` while a `save_episode` runs (see `datasets/fast_writer.py`);
  `uses_streaming_encoder(build)` gives a `LeRobotDataset` subclass its streaming video encoder through
  LeRobot's private `LeRobotDataset._build_streaming_encoder` (`STREAMING_ENCODER_METHODS`: what LeRobot's
  writer calls on it); `cancel_pending_videos(dataset)` through the `DatasetWriter` a dataset holds.
- `policies`: `normalizer_stats(step)`; `diffusion_global_conditioning(model, batch)` (LeRobot's private
  `DiffusionModel._prepare_global_conditioning`, for the FM-vs-diffusion benchmarks); `read_policy_config`,
  `policy_config_to_dict`, `policy_config_from_dict`, `config_dict_features`, `config_dict_normalization`
  (policy configs as LeRobot saves them); `policy_config_from_cli()` (the `--policy.path` config with
  overrides, from LeRobot's CLI parser state); `fresh_parser_state()` (that state cleared for one parse and
  restored after it).
- `envs`: `rollout(...)` (LeRobot's `lerobot.scripts.lerobot_eval.rollout`), `set_rollout_episode_length`
  (the private attribute `rollout` reads), `maniskill_state_dict(env)` (ManiSkill's private
  `BaseEnv._get_obs_state_dict`).
- `config_errors`: `reports_errors`, a `__post_init__` decorator that writes the config's ValueError /
  TypeError to stderr as one line while draccus parses a CLI (draccus replaces it with "Couldn't instantiate
  class ...") and `parse_failure(error)`, the one-line exit of a failed parse in this package's CLIs.
- `column_cache`: `ColumnCachedReader`, a `DatasetReader` subclass answering delta-timestamp queries of
  numeric keys from cached column tensors (LeRobot's `DatasetReader._query_hf_dataset`), and
  `enable_column_cache()`, which swaps the `DatasetReader` global of `lerobot.datasets.lerobot_dataset`
  (opt-in: `FLOWMPC_COLUMN_CACHE=1`).
- `shims`: `shim_problems()` lists every internal the installed libraries no longer have where a shim
  expects it (the tests require it to be empty).

The libraries themselves are imported only inside the functions that need them, so the version check runs
before any of them is loaded (`lerobot_flowmpc` imports this package first).
"""

from lerobot_flowmpc.compat import column_cache
from lerobot_flowmpc.compat.config_errors import already_reported, parse_failure, reports_errors
from lerobot_flowmpc.compat.envs import (
    ROLLOUT_EPISODE_LENGTH_ATTR,
    import_maniskill_tasks,
    maniskill_state_dict,
    rollout,
    set_rollout_episode_length,
)
from lerobot_flowmpc.compat.policies import (
    POLICY_CONFIG_ERRORS,
    config_dict_features,
    config_dict_normalization,
    diffusion_global_conditioning,
    fresh_parser_state,
    normalizer_stats,
    policy_config_from_cli,
    policy_config_from_dict,
    policy_config_to_dict,
    read_policy_config,
)
from lerobot_flowmpc.compat.shims import SHIM_CHECKS, shim_problems
from lerobot_flowmpc.compat.versions import (
    SUPPORTED,
    SupportedVersion,
    UnsupportedVersionError,
    UntestedVersionWarning,
    check_versions,
    installed_version,
    version_problem,
)
from lerobot_flowmpc.compat.writer import (
    STREAMING_ENCODER_METHODS,
    cancel_pending_videos,
    episode_write_shortcuts,
    streaming_encoder_methods,
    uses_streaming_encoder,
)

__all__ = [
    "already_reported",
    "column_cache",
    "POLICY_CONFIG_ERRORS",
    "ROLLOUT_EPISODE_LENGTH_ATTR",
    "SHIM_CHECKS",
    "STREAMING_ENCODER_METHODS",
    "SUPPORTED",
    "SupportedVersion",
    "UnsupportedVersionError",
    "UntestedVersionWarning",
    "cancel_pending_videos",
    "check_versions",
    "config_dict_features",
    "config_dict_normalization",
    "diffusion_global_conditioning",
    "episode_write_shortcuts",
    "fresh_parser_state",
    "import_maniskill_tasks",
    "installed_version",
    "maniskill_state_dict",
    "normalizer_stats",
    "parse_failure",
    "policy_config_from_cli",
    "policy_config_from_dict",
    "policy_config_to_dict",
    "read_policy_config",
    "reports_errors",
    "rollout",
    "set_rollout_episode_length",
    "shim_problems",
    "streaming_encoder_methods",
    "uses_streaming_encoder",
    "version_problem",
]
