"""lerobot_flowmpc: Flow Matching policies improved at test time with a world model and MPPI.

Importing this package registers, with LeRobot's config registries:
- the ``maniskill`` environment (``--env.type=maniskill``),
- the ``flow_matching`` policy (``--policy.type=flow_matching``),
- the ``flowmpc`` policy (``--policy.type=flowmpc``).
"""

from lerobot_flowmpc.datasets import check_env_matches
from lerobot_flowmpc.envs.configuration_maniskill import ManiSkillEnvConfig

__all__ = ["ManiSkillEnvConfig", "check_env_matches"]
