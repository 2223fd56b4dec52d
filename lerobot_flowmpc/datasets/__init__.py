"""Expert demonstrations as LeRobotDatasets: collection (`collect`), ManiSkill file conversion (`convert`),
and the env metadata check training / evaluation call (`check_env_matches`, from `env_metadata`)."""

from lerobot_flowmpc.datasets.env_metadata import ENV_META_FILE, check_env_matches, read_env_metadata

__all__ = ["ENV_META_FILE", "check_env_matches", "read_env_metadata"]
