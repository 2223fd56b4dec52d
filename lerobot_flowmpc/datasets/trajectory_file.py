"""Reading ManiSkill trajectory files (`.h5` + `.json` from `RecordEpisode`, `replay_trajectory`, RL or
motion-planning demos) for `convert.py`: the json and the env config it implies, and `Trajectory`, a lazy view
of one `traj_<i>` group that checks its structure and values before anything is written and returns its
observations (in the env's internal form) and columns.

Supported file obs modes: "state" (flat vector), "rgb+state" (flat `obs/state` + cameras), and "rgb" /
"rgb+state_dict" / "state_dict" (`obs/agent` + `obs/extra` [+ cameras]); see `convert.py` for the frame
alignment and the rewards.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch

from lerobot_flowmpc.datasets.features import DONE, REWARD, SUCCESS
from lerobot_flowmpc.envs.configuration_maniskill import (
    CONTROL_MODE_ACTION_DIM,
    PROPRIO_KEYS,
    STATE_KEYS,
    ManiSkillEnvConfig,
)


class ConversionError(ValueError):
    """A trajectory file that cannot be converted; the message names the problem and the fix."""


# Action bounds (low, high) per control mode: ManiSkill's Panda `single_action_space`. The delta controllers
# take normalised actions in [-1, 1]; pd_joint_pos takes the arm's joint targets within its joint limits
# (rad) and a normalised gripper action.
_PANDA_JOINT_LOW = (-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973, -1.0)
_PANDA_JOINT_HIGH = (2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973, 1.0)
ACTION_BOUNDS: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    "pd_ee_delta_pos": ((-1.0,) * 4, (1.0,) * 4),
    "pd_ee_delta_pose": ((-1.0,) * 7, (1.0,) * 7),
    "pd_joint_delta_pos": ((-1.0,) * 8, (1.0,) * 8),
    "pd_joint_pos": (_PANDA_JOINT_LOW, _PANDA_JOINT_HIGH),
}
ACTION_BOUND_TOL = 1e-4  # float32 rounding of the bounds above and of the recorded actions


def load_trajectory_json(h5_path: Path) -> dict[str, Any]:
    """The `.json` next to `h5_path` (same base name), with a clear error when missing or unreadable."""
    json_path = h5_path.with_suffix(".json")
    if not json_path.is_file():
        raise ConversionError(
            f"{json_path} not found: ManiSkill writes it next to the .h5 (env id, control mode, episodes); "
            "pass the .h5 whose .json sits beside it."
        )
    try:
        data = json.loads(json_path.read_text())
    except json.JSONDecodeError as err:
        raise ConversionError(
            f"{json_path} is not valid JSON ({err}); the file is truncated or corrupt."
        ) from err
    for key in ("env_info", "episodes"):
        if key not in data or data[key] is None:
            raise ConversionError(f"{json_path} has no '{key}'; it is not a ManiSkill trajectory json.")
    return data


def file_obs_mode(meta: dict[str, Any]) -> str | None:
    return (meta["env_info"].get("env_kwargs") or {}).get("obs_mode")


def env_config_from_trajectory(
    meta: dict[str, Any],
    obs_mode: str | None = None,
    privileged_state: bool = False,
    reward_mode: str = "sparse",
    camera_size: tuple[int, int] | None = None,
) -> ManiSkillEnvConfig:
    """A `ManiSkillEnvConfig` matching the file's env (task, control mode, camera size, episode length).

    `obs_mode` None: "rgb" when the file has cameras, else "state". `camera_size` (H, W) from the file when
    None; otherwise it must equal the file's (this converter does not resize).
    """
    env_info = meta["env_info"]
    env_id = env_info.get("env_id")
    if env_id not in STATE_KEYS:
        raise ConversionError(f"Trajectory env {env_id!r} is not supported; supported: {sorted(STATE_KEYS)}.")
    modes = {ep.get("control_mode") for ep in meta["episodes"]}
    modes.add((env_info.get("env_kwargs") or {}).get("control_mode"))
    modes.discard(None)
    if len(modes) != 1:
        raise ConversionError(
            f"Trajectory control mode is {'missing' if not modes else 'mixed: ' + str(sorted(modes))}; "
            "convert files recorded with one control mode (see `control_mode` in the .json)."
        )
    (control_mode,) = modes
    if control_mode not in CONTROL_MODE_ACTION_DIM:
        raise ConversionError(
            f"Unknown control mode {control_mode!r} in the trajectory json; supported: "
            f"{list(CONTROL_MODE_ACTION_DIM)} (replay it into one with "
            "mani_skill.trajectory.replay_trajectory "
            "--target-control-mode)."
        )
    file_mode = file_obs_mode(meta) or ""
    has_cams = "rgb" in file_mode.split("+")
    if obs_mode is None:
        obs_mode = "rgb" if has_cams else "state"
    if obs_mode == "rgb" and not has_cams:
        raise ConversionError(
            f"Cameras were asked for (obs_mode='rgb') but the file was recorded with obs_mode={file_mode!r} "
            "(no camera images); use --env.obs_mode=state or replay it with images "
            "(replay_trajectory --obs-mode rgb)."
        )
    sensor = (env_info.get("env_kwargs") or {}).get("sensor_configs") or {}
    kwargs: dict[str, Any] = dict(
        task=env_id,
        obs_mode=obs_mode,
        control_mode=control_mode,
        reward_mode=reward_mode,
        privileged_state=privileged_state,
        episode_length=int(env_info.get("max_episode_steps") or 50),
        sim_backend="cpu",
    )
    if camera_size is not None:
        kwargs["camera_height"], kwargs["camera_width"] = camera_size
    elif "width" in sensor and "height" in sensor:
        kwargs["camera_height"], kwargs["camera_width"] = int(sensor["height"]), int(sensor["width"])
    try:
        return ManiSkillEnvConfig(**kwargs)
    except ValueError as err:
        raise ConversionError(str(err)) from err


def _require(group: h5py.Group, path: str, traj: str, hint: str) -> h5py.Dataset | h5py.Group:
    if path not in group:
        raise ConversionError(f"{traj} has no '{path}' in the .h5; {hint}")
    return group[path]


class Trajectory:
    """Lazy view of one `traj_<i>` group; `validate()` checks structure and shapes without reading data."""

    def __init__(self, group: h5py.Group, name: str, cfg: ManiSkillEnvConfig, reward_from_file: bool):
        self.g, self.name, self.cfg, self.reward_from_file = group, name, cfg, reward_from_file

    def validate(self) -> int:
        """Number of transitions T; raises ConversionError on missing groups or inconsistent lengths."""
        g, name, cfg = self.g, self.name, self.cfg
        actions = _require(g, "actions", name, "the file is truncated or not a ManiSkill trajectory.")
        if not isinstance(actions, h5py.Dataset) or actions.ndim != 2 or actions.shape[1] != cfg.action_dim:
            raise ConversionError(
                f"{name}/actions has shape {getattr(actions, 'shape', None)}, expected (T, {cfg.action_dim}) "
                f"for "
                f"control_mode={cfg.control_mode!r}; the json and h5 disagree."
            )
        T = actions.shape[0]
        lengths = {"actions": T}
        for key in ("terminated", "truncated", "success"):
            lengths[key] = _require(g, key, name, "success/termination flags are needed for next.*").shape[0]
        if self.reward_from_file:
            lengths["rewards"] = _require(g, "rewards", name, "record with record_reward=True").shape[0]
        if "fail" in g:
            lengths["fail"] = g["fail"].shape[0]
        obs = _require(
            g, "obs", name, "record the trajectory with observations (RecordEpisode obs_mode != none)."
        )
        for path in self._obs_paths(obs):
            lengths[f"obs/{path}"] = obs[path].shape[0] - 1 if path else obs.shape[0] - 1
        bad = {k: v for k, v in lengths.items() if v != T}
        if bad:
            raise ConversionError(
                f"{name}: inconsistent lengths (T={T} actions, expected T+1 obs and T flags), got {bad}; "
                "the file is truncated or corrupt."
            )
        for cam in cfg.cameras:
            shape = obs[f"sensor_data/{cam}/rgb"].shape[1:]
            if shape != (cfg.camera_height, cfg.camera_width, 3):
                raise ConversionError(
                    f"{name}: camera {cam} images are {shape}, expected "
                    f"({cfg.camera_height}, {cfg.camera_width}, 3); pass the file's camera size."
                )
        return T

    def check_values(self, h5_path: Path) -> None:
        """Raise ConversionError on NaN/inf in the actions, rewards or (non-image) observations the
        conversion reads, or on actions outside the control mode's bounds (reads those arrays, no images)."""
        g, name, cfg = self.g, self.name, self.cfg
        obs = g["obs"]
        arrays = {"actions": g["actions"]}
        if self.reward_from_file:
            arrays["rewards"] = g["rewards"]
        for path in self._obs_paths(obs):
            if not path.startswith("sensor_data/"):
                arrays[f"obs/{path}" if path else "obs"] = obs[path] if path else obs
        fix = (
            f"the file is corrupt (data overwritten?): re-record it, or remove {name} from the episodes of "
            f"{h5_path.with_suffix('.json').name} to convert the others."
        )
        for key, data in arrays.items():
            values = data[:]  # (T or T+1, ...)
            if not np.issubdtype(values.dtype, np.floating):
                continue
            bad = ~np.isfinite(values)
            if bad.any():
                t = int(np.argwhere(bad)[0][0])
                raise ConversionError(
                    f"{h5_path}: {name}/{key} has non-finite values (NaN/inf), first at step {t}; {fix}"
                )
        actions = arrays["actions"][:]  # (T, A)
        low, high = (np.asarray(b, dtype=np.float64) for b in ACTION_BOUNDS[cfg.control_mode])
        out = (actions < low - ACTION_BOUND_TOL) | (actions > high + ACTION_BOUND_TOL)  # (T, A)
        if out.any():
            t, d = (int(i) for i in np.argwhere(out)[0])
            raise ConversionError(
                f"{h5_path}: {name}/actions[{t}, {d}] = {float(actions[t, d])!r} is outside the bounds "
                f"[{low[d]:g}, {high[d]:g}] of control_mode={cfg.control_mode!r}; {fix}"
            )

    def _obs_paths(self, obs: h5py.Group | h5py.Dataset) -> list[str]:
        """h5 paths under obs/ that the mapping reads ('' = obs itself is the flat state)."""
        cfg, name = self.cfg, self.name
        paths = [f"sensor_data/{cam}/rgb" for cam in cfg.cameras]
        if paths and isinstance(obs, h5py.Dataset):
            raise ConversionError(
                f"{name}/obs is a state-only vector but cameras were asked for; use --env.obs_mode=state."
            )
        for p in paths:
            _require(obs, p, name, "the file has no camera images for it; use --env.obs_mode=state.")
        if isinstance(obs, h5py.Dataset):  # obs_mode="state": flat privileged vector (T+1, D)
            if obs.ndim != 2 or obs.shape[1] != cfg.state_dim:
                raise ConversionError(
                    f"{name}/obs has shape {obs.shape}, expected (T+1, {cfg.state_dim}) "
                    f"(flat state of {cfg.task})."
                )
            return paths + [""]
        if "state" in obs and isinstance(obs["state"], h5py.Dataset):  # obs_mode="rgb+state"
            if obs["state"].shape[1:] != (cfg.state_dim,):
                raise ConversionError(
                    f"{name}/obs/state has shape {obs['state'].shape}, expected (T+1, {cfg.state_dim})."
                )
            return paths + ["state"]
        # dict observations: agent/* and extra/* entries of the privileged layout
        needed = [k for k, _ in STATE_KEYS[cfg.task]] if self._needs_full_state() else list(PROPRIO_KEYS)
        missing = [k for k in needed if k not in obs]
        if missing:
            what = (
                "privileged state (--env.privileged_state=true / --env.obs_mode=state)"
                if self._needs_full_state()
                else "state"
            )
            raise ConversionError(
                f"{name}/obs lacks {missing}, needed for the {what}; record with obs_mode 'state', "
                "'rgb+state' or "
                "'rgb+state_dict', or convert without the privileged state."
            )
        return paths + [k for k, _ in STATE_KEYS[cfg.task] if k in obs]

    def _needs_full_state(self) -> bool:
        return self.cfg.privileged_state or self.cfg.obs_mode == "state"

    def ms_observation(self) -> dict[str, Any] | torch.Tensor:
        """The episode's first T observations in the env's internal form (what `map_observation` takes); the
        last one (after the final action) is dropped, so it is not even read. One slice per h5 array."""
        obs, cfg = self.g["obs"], self.cfg
        T = self.g["actions"].shape[0]
        if isinstance(obs, h5py.Dataset):
            state = obs[:T]  # (T, D_priv)
        elif "state" in obs and isinstance(obs["state"], h5py.Dataset):
            state = obs["state"][:T]  # (T, D_priv)
        else:  # assemble the flat vector by name; entries the file lacks stay NaN (unused)
            cols = []
            for key, width in STATE_KEYS[cfg.task]:
                if key in obs:
                    cols.append(np.asarray(obs[key][:T], dtype=np.float32).reshape(T, width))  # (T, width)
                else:
                    cols.append(np.full((T, width), np.nan, dtype=np.float32))
            state = np.concatenate(cols, axis=1)  # (T, D_priv)
        state_t = torch.from_numpy(np.ascontiguousarray(state, dtype=np.float32))
        if cfg.obs_mode == "state":
            return state_t
        sensors = {cam: {"rgb": torch.from_numpy(obs[f"sensor_data/{cam}/rgb"][:T])} for cam in cfg.cameras}
        return {"state": state_t, "sensor_data": sensors}  # rgb: (T, H, W, 3) uint8

    def columns(self) -> dict[str, np.ndarray]:
        """next.reward (T,) float32, next.done (T,) bool, next.success (T,) bool, action (T, A) float32."""
        g = self.g
        success = g["success"][:].astype(bool)
        if self.reward_from_file:
            reward = g["rewards"][:].astype(np.float32)
        else:  # ManiSkill's sparse reward: success - fail
            reward = success.astype(np.float32)
            if "fail" in g:
                reward = reward - g["fail"][:].astype(np.float32)
        return {
            "action": g["actions"][:].astype(np.float32),
            REWARD: reward,
            DONE: g["terminated"][:].astype(bool) | g["truncated"][:].astype(bool),
            SUCCESS: success,
        }


__all__ = ["ACTION_BOUNDS", "ConversionError", "Trajectory", "env_config_from_trajectory", "file_obs_mode",
           "load_trajectory_json"]
