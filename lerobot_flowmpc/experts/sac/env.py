"""ManiSkill in privileged flat-state mode behind one batched torch interface (training and evaluation)."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


def _check_env_id(env_id: str) -> None:
    import gymnasium as gym

    from lerobot_flowmpc.compat import import_maniskill_tasks

    import_maniskill_tasks()

    if env_id not in gym.registry:
        raise ValueError(
            f"unknown ManiSkill env id {env_id!r}; pass a registered id such as 'PickCube-v1' "
            "(see mani_skill.utils.registration.REGISTERED_ENVS)"
        )


def make_sac_state_env(env_id: str, control_mode: str, reward_mode: str, sim_backend: str, num_envs: int):
    """One raw ManiSkill env (`gym.make`) in privileged flat-state mode with the given reward mode, as SAC
    trains on (num_envs must be 1 for the CPU backend; the GPU backend batches num_envs sub-scenes), its
    contact flags true after reset as in the LeRobot env (`envs/contact_flags.py`, the pick tasks)."""
    import gymnasium as gym

    from lerobot_flowmpc.envs.contact_flags import reset_contact_flags
    from lerobot_flowmpc.envs.maniskill import derive_state_layout

    _check_env_id(env_id)
    backend = "physx_cpu" if sim_backend == "cpu" else "physx_cuda"
    try:
        env = gym.make(env_id, num_envs=num_envs, obs_mode="state", control_mode=control_mode,
                       reward_mode=reward_mode, sim_backend=backend, render_mode=None)
    except (AssertionError, KeyError, ValueError) as e:  # ManiSkill asserts on unknown controllers
        raise ValueError(f"cannot make {env_id} with control_mode={control_mode!r}, "
                         f"reward_mode={reward_mode!r}: {e}") from e
    return reset_contact_flags(env, env_id, derive_state_layout(env))


class StateVecEnv:
    """N ManiSkill envs in state mode behind one batched torch interface with time-limit-only episodes.

    Terminations are ignored (ManiSkill's evaluation convention); each env auto-resets after
    `max_episode_steps`. CPU: N separate single-env instances stepped in a loop. GPU: one physx_cuda
    instance with N sub-scenes through `ManiSkillVectorEnv`.
    """

    def __init__(self, env_id: str, control_mode: str, reward_mode: str, sim_backend: str, num_envs: int,
                 seed: int):
        self.num_envs = num_envs
        self.sim_backend = sim_backend
        self._rng = np.random.default_rng(seed)
        if sim_backend == "cpu":
            self.envs = [make_sac_state_env(env_id, control_mode, reward_mode, "cpu", 1)
                         for _ in range(num_envs)]
            base = self.envs[0].unwrapped
        else:
            from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv

            raw = make_sac_state_env(env_id, control_mode, reward_mode, "gpu", num_envs)
            self.vec = ManiSkillVectorEnv(raw, num_envs, ignore_terminations=True, record_metrics=False)
            base = self.vec.base_env
        from mani_skill.utils import gym_utils

        self.max_episode_steps = int(gym_utils.find_max_episode_steps_value(
            self.envs[0] if sim_backend == "cpu" else raw))
        obs_space, act_space = base.single_observation_space, base.single_action_space
        self.obs_dim = int(np.prod(obs_space.shape))
        self.action_dim = int(np.prod(act_space.shape))
        self.action_low = np.asarray(act_space.low, dtype=np.float32).reshape(-1)
        self.action_high = np.asarray(act_space.high, dtype=np.float32).reshape(-1)
        self.elapsed = np.zeros(num_envs, dtype=np.int64)

    def _seed(self) -> int:
        return int(self._rng.integers(0, 2**31 - 1))

    def reset(self, seeds: list[int] | None = None) -> Tensor:
        """Reset all envs (with the given seeds, else fresh seeds from this env's rng) -> obs (N, D)."""
        seeds = seeds if seeds is not None else [self._seed() for _ in range(self.num_envs)]
        self.elapsed[:] = 0
        if self.sim_backend == "cpu":
            return torch.cat([env.reset(seed=s)[0].float().cpu()
                              for env, s in zip(self.envs, seeds, strict=True)])  # N x (1, D) -> (N, D)
        return self.vec.reset(seed=seeds)[0].float()

    def step(self, action: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """action (N, A) -> (obs_after_autoreset (N, D), true_next_obs (N, D), reward (N,), success (N,),
        episode_done (N,) bool). `true_next_obs` is the observation the action led to (before any reset)."""
        self.elapsed += 1
        if self.sim_backend == "cpu":
            out = [env.step(action[i:i + 1].cpu()) for i, env in enumerate(self.envs)]
            next_obs = torch.cat([o[0].float().cpu() for o in out])  # N x (1, D) -> (N, D)
            reward = torch.cat([torch.as_tensor(o[1]).float().reshape(1).cpu() for o in out])  # (N,)
            success = torch.cat([torch.as_tensor(o[4]["success"]).reshape(1).cpu() for o in out])  # (N,)
            done = torch.as_tensor(self.elapsed >= self.max_episode_steps)
            obs = next_obs.clone()
            for i in np.flatnonzero(done.numpy()):
                obs[i] = self.envs[i].reset(seed=self._seed())[0].float().cpu()[0]
                self.elapsed[i] = 0
            return obs, next_obs, reward, success.bool(), done
        obs, reward, _, trunc, info = self.vec.step(action)
        done = trunc.bool()
        next_obs = obs.float().clone()
        success = info["success"]
        if "final_observation" in info:
            next_obs[done] = info["final_observation"][done].float()
            success = info["final_info"]["success"]
            self.elapsed[done.cpu().numpy()] = 0
        return obs.float(), next_obs, reward.float(), success.bool(), done

    def close(self) -> None:
        for env in getattr(self, "envs", []):
            env.close()
        if hasattr(self, "vec"):
            self.vec.close()
