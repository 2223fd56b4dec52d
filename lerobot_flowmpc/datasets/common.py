"""The names this module held before it was split by concern; kept so that imports of them keep working.
New code imports from the modules themselves:

- `features`: `lerobot_features` and the reward / done / success feature names.
- `env_metadata`: the `meta/maniskill_env.json` sidecar and `check_env_matches`.
- `writer_options`: `WriterOptions` (the dataset CLIs' output options are `DatasetOutputConfig` there).
- `writing`: `create_dataset`, `atomic_output_dir`, `abandon_dataset`, `quiet_writer_logs`.
"""

from lerobot_flowmpc.datasets.env_metadata import (
    ENV_META_FILE,
    MATCH_KEYS,
    check_env_matches,
    env_metadata,
    read_env_metadata,
    write_env_metadata,
)
from lerobot_flowmpc.datasets.features import DONE, REWARD, SUCCESS, lerobot_features
from lerobot_flowmpc.datasets.writer_options import (
    DEFAULT_CRF,
    DEFAULT_PRESETS,
    VCODECS,
    WriterOptions,
)
from lerobot_flowmpc.datasets.writing import (
    MAX_QUEUED_FRAMES,
    abandon_dataset,
    atomic_output_dir,
    create_dataset,
    quiet_writer_logs,
)

__all__ = [
    "DEFAULT_CRF",
    "DEFAULT_PRESETS",
    "DONE",
    "ENV_META_FILE",
    "MATCH_KEYS",
    "MAX_QUEUED_FRAMES",
    "REWARD",
    "SUCCESS",
    "VCODECS",
    "WriterOptions",
    "abandon_dataset",
    "atomic_output_dir",
    "check_env_matches",
    "create_dataset",
    "env_metadata",
    "lerobot_features",
    "quiet_writer_logs",
    "read_env_metadata",
    "write_env_metadata",
]
