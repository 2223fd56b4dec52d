"""Expert demonstrations as LeRobotDatasets: collection (`collect`), ManiSkill file conversion (`convert`),
and
the env metadata check training / evaluation call (`check_env_matches`)."""

from lerobot_flowmpc.datasets.common import ENV_META_FILE, check_env_matches, read_env_metadata

__all__ = ["ENV_META_FILE", "check_env_matches", "read_env_metadata"]
