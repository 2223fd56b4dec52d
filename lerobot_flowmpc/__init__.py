"""lerobot_flowmpc: Flow Matching policies improved at test time with a world model and MPPI.

Importing this package registers, with LeRobot's config registries:
- the ``maniskill`` environment (``--env.type=maniskill``),
- the ``flow_matching`` policy (``--policy.type=flow_matching``),
- the ``flowmpc`` policy (``--policy.type=flowmpc``);
and, with ``FLOWMPC_COLUMN_CACHE=1`` in the environment, makes LeRobotDataset windows faster
(``compat.column_cache``).
"""

# First: checks the installed LeRobot, datasets and ManiSkill versions before anything imports them.
from lerobot_flowmpc import compat  # noqa: F401
from lerobot_flowmpc.datasets import check_env_matches
from lerobot_flowmpc.envs.configuration_maniskill import ManiSkillEnvConfig
from lerobot_flowmpc.policies.flow_matching.configuration_flow_matching import FlowMatchingConfig
from lerobot_flowmpc.policies.flowmpc.configuration_flowmpc import FlowMPCConfig

compat.column_cache.enable_from_environment()

__all__ = ["FlowMPCConfig", "FlowMatchingConfig", "ManiSkillEnvConfig", "check_env_matches"]
