"""Contact-derived observation flags made true after `reset`.

ManiSkill computes `extra/is_grasped` from the physics engine's contact report, and that report is the one
of the last *simulated step*: `reset` sets new poses but simulates nothing, so the first observation of an
episode carries the previous episode's grasp (1 after an episode that ended holding the object). That made
a policy's first input depend on whatever ran before it in the same process. At the initial state of the
tasks in `UNGRASPED_AT_RESET` the gripper is open and away from the object, so the true flag is 0; this
wrapper writes that value into the rows `reset` touched (all, or `options["env_idx"]` for a partial reset).
A reset to saved states (`options["reset_to_env_states"]`) may restore a grasp: there the flags stay
ManiSkill's.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import torch

# Entries of ManiSkill's flat state that come from the contact report.
CONTACT_FLAG_KEYS = ("extra/is_grasped",)
# Tasks whose every initial state has the gripper open and away from the object (other tasks are left as
# ManiSkill makes them: some may start holding something).
UNGRASPED_AT_RESET = ("PickCube-v1", "PickSingleYCB-v1")


class ResetContactFlags(gym.Wrapper):
    """Zero the contact-derived `flag_slices` of the flat state (the obs, or obs["state"]) after `reset`."""

    def __init__(self, env: gym.Env, flag_slices: list[slice]):
        super().__init__(env)
        self.flag_slices = list(flag_slices)

    def reset(self, *, seed: Any = None, options: dict | None = None) -> tuple[Any, dict]:
        obs, info = self.env.reset(seed=seed, options=options)
        if not self.flag_slices or "reset_to_env_states" in (options or {}):
            return obs, info
        rows = (options or {}).get("env_idx")
        rows = slice(None) if rows is None else torch.as_tensor(rows, dtype=torch.long)  # (n_reset,)
        if isinstance(obs, dict):
            obs = {**obs, "state": self._zeroed(obs["state"], rows)}
        else:
            obs = self._zeroed(obs, rows)
        return obs, info

    def _zeroed(self, state: torch.Tensor, rows: slice | torch.Tensor) -> torch.Tensor:
        state = state.clone()  # (N, D_priv)
        if isinstance(rows, torch.Tensor):
            rows = rows.to(state.device)
        for flag in self.flag_slices:
            state[rows, flag] = 0
        return state


def reset_contact_flags(env: gym.Env, task: str, layout: dict[str, slice]) -> gym.Env:
    """`env` wrapped so that the `CONTACT_FLAG_KEYS` present in its state `layout` are 0 after reset, for
    the tasks in `UNGRASPED_AT_RESET`; any other task's env unchanged."""
    if task not in UNGRASPED_AT_RESET:
        return env
    return ResetContactFlags(env, [layout[k] for k in CONTACT_FLAG_KEYS if k in layout])
