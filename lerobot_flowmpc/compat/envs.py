"""Envs as LeRobot's evaluation loop and ManiSkill see them: `rollout` itself, the private attribute it
reads an episode's length from, ManiSkill's private state dict, and the (optional) ManiSkill import."""

from __future__ import annotations

from typing import Any

# What LeRobot's `rollout` reads each env's episode length from (`env.call(...)`; gymnasium's TimeLimit
# name).
ROLLOUT_EPISODE_LENGTH_ATTR = "_max_episode_steps"


def rollout(*args: Any, **kwargs: Any) -> dict:
    """LeRobot's evaluation loop, `lerobot.scripts.lerobot_eval.rollout` (same arguments and result;
    imported on first call, since its module loads LeRobot's whole evaluation script)."""
    from lerobot.scripts.lerobot_eval import rollout as lerobot_rollout

    return lerobot_rollout(*args, **kwargs)


def import_maniskill_tasks() -> None:
    """Import `mani_skill.envs` (registers its tasks with gymnasium); mani-skill is optional for the
    policies and planner, so a missing install is one line naming the pin."""
    from lerobot_flowmpc.compat.versions import SUPPORTED

    try:
        import mani_skill.envs  # noqa: F401
    except ImportError as e:
        pin = next(f"{s.package}{s.specifier}" for s in SUPPORTED if s.package == "mani-skill")
        raise ImportError(f"the ManiSkill envs need mani-skill ({e}): pip install '{pin}'") from e


def set_rollout_episode_length(env: Any, steps: int) -> None:
    """Tell `rollout` that episodes of `env` (a single env or a vector env) last `steps` steps."""
    setattr(env, ROLLOUT_EPISODE_LENGTH_ATTR, steps)


def maniskill_state_dict(env: Any) -> dict:
    """A ManiSkill env's privileged state as the nested dict its flat "state" observation concatenates
    depth-first ({"agent": {...}, "extra": {...}}, tensors (N,) or (N, k)); `env` may be wrapped."""
    base = env.unwrapped
    return base._get_obs_state_dict(base.get_info())
