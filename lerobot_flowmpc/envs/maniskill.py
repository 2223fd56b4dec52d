"""ManiSkill3 envs behind LeRobot's VectorEnv interface: construction, observation mapping, metrics.

- `make_maniskill_env(cfg, num_envs, sim_backend)`: the raw ManiSkill env (`gym.make`), with clear errors
  for a missing Vulkan driver or missing YCB assets, and the contact flags true after reset
  (`contact_flags.py`: ManiSkill's `is_grasped` would otherwise be the previous episode's).
- `map_observation(ms_obs, cfg)`: ManiSkill obs (internally always obs_mode "rgb+state" or "state", so the
  flat privileged state is available) -> LeRobot raw dict of batched numpy arrays.
- `ManiSkillLeRobotEnv`: one CPU ManiSkill env as a standard (unbatched, numpy) gym env.
- `ManiSkillGPUVectorEnv`: one batched `physx_cuda` ManiSkill env as a numpy `gym.vector.VectorEnv`.
- `make_vector_env(cfg, n_envs, use_async_envs)`: what `ManiSkillEnvConfig.create_envs` returns.

Per step, `info["is_success"]` is ManiSkill's success flag; on the last step of an episode the info (and so
the vector env's `final_info`) also carries `success_once` (anytime success) and `success_at_end` (end
success). Terminations are ignored: every episode runs `cfg.episode_length` steps.
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from lerobot_flowmpc import compat
from lerobot_flowmpc.envs.configuration_maniskill import (
    PROPRIO_KEYS,
    STATE_KEYS,
    ManiSkillEnvConfig,
    layout_slices,
)
from lerobot_flowmpc.envs.contact_flags import reset_contact_flags

ROBOT_UIDS = "panda"
YCB_DOWNLOAD_CMD = "python -m mani_skill.utils.download_asset ycb"
VULKAN_FIX = (
    "run ./setup.sh, or install the Mesa >= 24 Vulkan driver (mesa-vulkan-drivers, libvulkan1) "
    "or an NVIDIA driver with Vulkan"
)
# Reset options ManiSkill understands; anything else (e.g. LeRobot's rollout marker) is dropped.
_MS_RESET_OPTIONS = ("reconfigure", "env_idx", "reset_to_env_states")


def state_layout(task: str) -> dict[str, slice]:
    """{name: slice} of ManiSkill's flat privileged state of `task` ("extra/obj_pose" -> slice(29, 36))."""
    if task not in STATE_KEYS:
        raise ValueError(f"Unknown ManiSkill task {task!r}; choose one of {sorted(STATE_KEYS)}.")
    return layout_slices(STATE_KEYS[task])


def derive_state_layout(ms_env: gym.Env) -> dict[str, slice]:
    """{name: slice} derived from a live ManiSkill env's state dict (the ground truth for `state_layout`)."""
    state_dict = compat.maniskill_state_dict(ms_env)
    keys = []

    def walk(d: dict, prefix: str) -> None:
        for k, v in d.items():
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}/")
            else:
                keys.append((f"{prefix}{k}", 1 if v.ndim == 1 else int(v.shape[-1])))  # v: (N,) or (N, k)

    walk(state_dict, "")
    return layout_slices(tuple(keys))


def _internal_obs_mode(cfg: ManiSkillEnvConfig) -> str:
    # "rgb+state" = camera data plus the flat privileged state vector (identical to obs_mode="state")
    return "rgb+state" if cfg.obs_mode == "rgb" else "state"


def maniskill_make_kwargs(cfg: ManiSkillEnvConfig, num_envs: int, sim_backend: str) -> dict[str, Any]:
    """Keyword arguments for `gym.make(cfg.task, **kwargs)`; sim_backend is "cpu" or "gpu"."""
    kwargs: dict[str, Any] = dict(
        num_envs=num_envs,
        obs_mode=_internal_obs_mode(cfg),
        control_mode=cfg.control_mode,
        reward_mode=cfg.reward_mode,
        robot_uids=ROBOT_UIDS,
        robot_init_qpos_noise=cfg.robot_init_qpos_noise,
        sim_backend="physx_cuda" if sim_backend == "gpu" else "physx_cpu",
        sensor_configs=dict(width=cfg.camera_width, height=cfg.camera_height),
        human_render_camera_configs=dict(width=cfg.render_size, height=cfg.render_size),
        render_mode="rgb_array" if cfg.render else None,
        max_episode_steps=cfg.episode_length,
    )
    if sim_backend == "cpu" and not torch.cuda.is_available():
        kwargs["render_backend"] = "cpu"  # avoid ManiSkill probing for a CUDA renderer
    return kwargs


def _check_assets(task: str) -> None:
    from mani_skill.utils import assets

    if task == "PickSingleYCB-v1" and not assets.is_data_source_downloaded("ycb"):
        src = assets.DATA_SOURCES["ycb"]
        raise FileNotFoundError(
            f"{task} needs ManiSkill's YCB assets, not found at {src.output_dir / src.target_path}; "
            f"download them with `{YCB_DOWNLOAD_CMD}` (or point MS_ASSET_DIR at a folder holding them)."
        )


def _is_vulkan_error(err: BaseException) -> bool:
    msg = str(err).lower()
    return any(s in msg for s in ("rendering device", "vulkan", "vk::", "vk_error", "find a render"))


def make_maniskill_env(cfg: ManiSkillEnvConfig, num_envs: int = 1, sim_backend: str = "cpu") -> gym.Env:
    """The raw ManiSkill env (torch, batched) for `cfg`; sim_backend is "cpu" or "gpu"."""
    compat.import_maniskill_tasks()

    _check_assets(cfg.task)
    kwargs = maniskill_make_kwargs(cfg, num_envs=num_envs, sim_backend=sim_backend)
    try:
        env = gym.make(cfg.task, **kwargs)
    except RuntimeError as err:
        if _is_vulkan_error(err):
            msg = f"ManiSkill found no usable Vulkan driver ({err}); fix: {VULKAN_FIX}."
            raise RuntimeError(msg) from None
        raise
    control_freq = env.unwrapped.control_freq
    if control_freq != cfg.fps:
        env.close()
        raise ValueError(f"fps={cfg.fps} differs from {cfg.task}'s control frequency {control_freq} Hz; "
                         f"set --env.fps={control_freq}.")
    layout = derive_state_layout(env)
    if layout != state_layout(cfg.task):
        env.close()
        raise RuntimeError(
            f"ManiSkill's state layout for {cfg.task} is {layout}, not the declared "
            f"{state_layout(cfg.task)}; this package supports mani-skill 3.0.1 with the Panda arm."
        )
    return reset_contact_flags(env, cfg.task, layout)


def map_observation(ms_obs: dict | torch.Tensor, cfg: ManiSkillEnvConfig) -> dict[str, Any]:
    """ManiSkill observation (batched torch) -> LeRobot raw dict of batched numpy arrays.

    Returns {"pixels": {cam: uint8 (N, H, W, 3)}, "agent_pos": float32 (N, D_state),
    "environment_state": float32 (N, D_priv)}, the last key only if cfg.privileged_state.
    """
    state = ms_obs["state"] if cfg.obs_mode == "rgb" else ms_obs  # (N, D_priv)
    state = state.detach().to("cpu", torch.float32).numpy()
    out: dict[str, Any] = {}
    if cfg.obs_mode == "rgb":
        sensors = ms_obs["sensor_data"]
        missing = [c for c in cfg.cameras if c not in sensors]
        if missing:
            raise RuntimeError(f"ManiSkill returned cameras {list(sensors)}, expected {list(cfg.cameras)}.")
        out["pixels"] = {
            cam: sensors[cam]["rgb"].detach().to("cpu").numpy().astype(np.uint8, copy=False)  # (N, H, W, 3)
            for cam in cfg.cameras
        }
        layout = cfg.state_layout
        out["agent_pos"] = np.concatenate([state[:, layout[k]] for k in PROPRIO_KEYS], axis=1)  # (N, D_s)
    else:
        out["agent_pos"] = state
    if cfg.privileged_state:
        out["environment_state"] = state.copy()
    return out


def _observation_space(cfg: ManiSkillEnvConfig) -> gym.spaces.Dict:
    spaces: dict[str, gym.Space] = {}
    if cfg.cameras:
        spaces["pixels"] = gym.spaces.Dict(
            {
                cam: gym.spaces.Box(0, 255, (cfg.camera_height, cfg.camera_width, 3), dtype=np.uint8)
                for cam in cfg.cameras
            }
        )
    spaces["agent_pos"] = gym.spaces.Box(-np.inf, np.inf, (cfg.agent_pos_dim,), dtype=np.float32)
    if cfg.privileged_state:
        spaces["environment_state"] = gym.spaces.Box(-np.inf, np.inf, (cfg.state_dim,), dtype=np.float32)
    return gym.spaces.Dict(spaces)


def _index(tree: Any, i: int) -> Any:
    if isinstance(tree, dict):
        return {k: _index(v, i) for k, v in tree.items()}
    return tree[i]


def _to_numpy(x: Any) -> np.ndarray:
    return x.detach().to("cpu").numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def _ms_reset_options(options: dict | None) -> dict:
    return {k: v for k, v in (options or {}).items() if k in _MS_RESET_OPTIONS}


class ManiSkillLeRobotEnv(gym.Env):
    """One CPU ManiSkill env with LeRobot's raw observation dict, numpy in/out, no batch dim."""

    def __init__(self, cfg: ManiSkillEnvConfig):
        self.cfg = cfg
        self.ms_env = make_maniskill_env(cfg, num_envs=1, sim_backend="cpu")
        self.metadata = {"render_modes": ["rgb_array"], "render_fps": cfg.fps}
        self.render_mode = "rgb_array"
        self.observation_space = _observation_space(cfg)
        space = self.ms_env.unwrapped.single_action_space
        self.action_space = gym.spaces.Box(space.low, space.high, space.shape, dtype=np.float32)
        compat.set_rollout_episode_length(self, cfg.episode_length)
        self.task = cfg.task
        self.task_description = cfg.task_description
        self._success_once = False
        self._last_obs: dict[str, Any] | None = None
        # ManiSkill's boolean task flags after each step of the current episode (e.g. PickCube's is_grasped,
        # is_obj_placed, is_robot_static), and those of the last finished one (vector envs reset a finished
        # sub-env in the same step), for failure analysis (benchmarks/failure_modes.py).
        self.task_flags: list[dict[str, bool]] = []
        self.finished_task_flags: list[dict[str, bool]] = []

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        ms_obs, ms_info = self.ms_env.reset(seed=seed, options=_ms_reset_options(options))
        self._success_once = False
        self.task_flags = []
        self._last_obs = _index(map_observation(ms_obs, self.cfg), 0)
        return self._last_obs, {"is_success": bool(ms_info["success"][0])}

    def step(self, action: np.ndarray):
        action = torch.as_tensor(np.asarray(action, dtype=np.float32)[None])  # (1, A)
        ms_obs, reward, _terminated, truncated, ms_info = self.ms_env.step(action)
        success = bool(ms_info["success"][0])
        self._success_once |= success
        self.task_flags.append(
            {k: bool(v[0]) for k, v in ms_info.items() if torch.is_tensor(v) and v.dtype == torch.bool}
        )
        self._last_obs = _index(map_observation(ms_obs, self.cfg), 0)
        truncated = bool(_to_numpy(truncated).reshape(-1)[0])
        info: dict[str, Any] = {"is_success": success}
        if truncated:
            self.finished_task_flags = self.task_flags
            info["success_once"] = self._success_once
            info["success_at_end"] = success
        return self._last_obs, float(_to_numpy(reward).reshape(-1)[0]), False, truncated, info

    def render(self) -> np.ndarray:
        """uint8 (H, W, 3) frame: ManiSkill's render camera, or the first observation camera."""
        if self.cfg.render:
            return _to_numpy(self.ms_env.render())[0].astype(np.uint8, copy=False)
        if self._last_obs is not None and "pixels" in self._last_obs:
            return next(iter(self._last_obs["pixels"].values()))
        return np.zeros((self.cfg.camera_height, self.cfg.camera_width, 3), dtype=np.uint8)

    def close(self) -> None:
        self.ms_env.close()


def make_single_env(cfg: ManiSkillEnvConfig) -> ManiSkillLeRobotEnv:
    """Factory for one CPU env (module-level so AsyncVectorEnv workers can unpickle it)."""
    return ManiSkillLeRobotEnv(cfg)


class ManiSkillGPUVectorEnv(gym.vector.VectorEnv):
    """One batched ManiSkill env (`physx_cuda`, `num_envs` parallel) as a numpy VectorEnv.

    Same-step autoreset: when sub-envs finish, `info["final_info"]` holds their last info (with
    `success_once` / `success_at_end`), `info["final_obs"]` their last observation, and the returned
    observation is already that of the next episode.
    """

    def __init__(self, cfg: ManiSkillEnvConfig, num_envs: int, ms_env: gym.Env | None = None):
        self.cfg = cfg
        self.ms_env = ms_env if ms_env is not None else make_maniskill_env(cfg, num_envs, sim_backend="gpu")
        self.num_envs = num_envs
        self.metadata = {"render_modes": ["rgb_array"], "render_fps": cfg.fps, "autoreset_mode": "SameStep"}
        self.render_mode = "rgb_array"
        self.single_observation_space = _observation_space(cfg)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, num_envs)
        space = self.ms_env.unwrapped.single_action_space
        self.single_action_space = gym.spaces.Box(space.low, space.high, space.shape, dtype=np.float32)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        compat.set_rollout_episode_length(self, cfg.episode_length)
        self.task = cfg.task
        self.task_description = cfg.task_description
        self._device = self.ms_env.unwrapped.device
        self._success_once = torch.zeros(num_envs, dtype=torch.bool, device=self._device)
        self._last_obs: dict[str, Any] | None = None

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        if seed is not None and not isinstance(seed, int):
            seed = [int(s) for s in seed]
        ms_obs, ms_info = self.ms_env.reset(seed=seed, options=_ms_reset_options(options))
        self._success_once[:] = False
        self._last_obs = map_observation(ms_obs, self.cfg)
        return self._last_obs, {"is_success": _to_numpy(ms_info["success"]).astype(bool)}

    def step(self, actions: np.ndarray):
        actions = torch.as_tensor(np.asarray(actions, dtype=np.float32), device=self._device)  # (N, A)
        ms_obs, reward, _terminated, truncated, ms_info = self.ms_env.step(actions)
        success = ms_info["success"].to(torch.bool)  # (N,)
        self._success_once |= success
        obs = map_observation(ms_obs, self.cfg)
        truncated = _to_numpy(truncated).astype(bool).reshape(self.num_envs)
        terminated = np.zeros(self.num_envs, dtype=bool)
        info: dict[str, Any] = {"is_success": _to_numpy(success).astype(bool)}
        if truncated.any():
            done = truncated
            final_info = {
                "is_success": info["is_success"],
                "_is_success": done,
                "success_once": _to_numpy(self._success_once).astype(bool),
                "_success_once": done,
                "success_at_end": info["is_success"].copy(),
                "_success_at_end": done,
            }
            info["final_info"], info["_final_info"] = final_info, done
            info["final_obs"], info["_final_obs"] = obs, done
            idx = torch.as_tensor(np.flatnonzero(done), device=self._device)
            new_obs, _ = self.ms_env.reset(options={"env_idx": idx})
            new_obs = map_observation(new_obs, self.cfg)
            obs = _merge(obs, new_obs, done)
            self._success_once[idx] = False
        self._last_obs = obs
        return obs, _to_numpy(reward).astype(np.float32).reshape(self.num_envs), terminated, truncated, info

    def render(self) -> np.ndarray:
        """uint8 (N, H, W, 3) frames, one per sub-env."""
        if self.cfg.render:
            return _to_numpy(self.ms_env.render()).astype(np.uint8, copy=False)
        if self._last_obs is not None and "pixels" in self._last_obs:
            return next(iter(self._last_obs["pixels"].values()))
        return np.zeros((self.num_envs, self.cfg.camera_height, self.cfg.camera_width, 3), dtype=np.uint8)

    def call(self, name: str, *args, **kwargs) -> tuple:
        """Per-sub-env results, like `SyncVectorEnv.call` ("render" gives one frame per sub-env)."""
        if name == "render":
            return tuple(self.render())
        attr = getattr(self, name)
        value = attr(*args, **kwargs) if callable(attr) else attr
        return tuple(value for _ in range(self.num_envs))

    def get_attr(self, name: str) -> tuple:
        return tuple(getattr(self, name) for _ in range(self.num_envs))

    def close_extras(self, **kwargs) -> None:
        self.ms_env.close()


def _merge(old: dict, new: dict, mask: np.ndarray) -> dict:
    """Take `new[i]` where mask[i] else `old[i]`, recursively over the obs dict."""
    out = {}
    for k, v in old.items():
        if isinstance(v, dict):
            out[k] = _merge(v, new[k], mask)
        else:
            out[k] = np.where(mask.reshape((-1,) + (1,) * (v.ndim - 1)), new[k], v)
    return out


def make_vector_env(
    cfg: ManiSkillEnvConfig, n_envs: int, use_async_envs: bool = False
) -> gym.vector.VectorEnv:
    """CPU: a Sync/Async VectorEnv of `ManiSkillLeRobotEnv`; GPU: one `ManiSkillGPUVectorEnv`."""
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}.")
    if cfg.resolved_sim_backend == "gpu":
        if not torch.cuda.is_available():
            raise ValueError("sim_backend='gpu' needs a CUDA device; none found. Use --env.sim_backend=cpu.")
        return ManiSkillGPUVectorEnv(cfg, n_envs)
    fns = [functools.partial(make_single_env, cfg) for _ in range(n_envs)]
    autoreset = gym.vector.AutoresetMode.SAME_STEP
    if use_async_envs and n_envs > 1:
        return gym.vector.AsyncVectorEnv(fns, context="forkserver", autoreset_mode=autoreset)
    return gym.vector.SyncVectorEnv(fns, autoreset_mode=autoreset)


__all__ = [
    "ManiSkillGPUVectorEnv",
    "ManiSkillLeRobotEnv",
    "derive_state_layout",
    "make_maniskill_env",
    "make_single_env",
    "make_vector_env",
    "map_observation",
    "maniskill_make_kwargs",
    "state_layout",
]
