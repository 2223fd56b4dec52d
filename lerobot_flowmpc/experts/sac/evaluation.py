"""Roll out a state policy for one full episode per seed (terminations ignored) and report success."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from tqdm import tqdm

from .env import StateVecEnv


def evaluate_expert(policy: Callable[[np.ndarray], np.ndarray], env_id: str, control_mode: str,
                    seeds: list[int], num_envs: int = 1, sim_backend: str = "cpu",
                    reward_mode: str = "normalized_dense", progress: bool = False,
                    envs: StateVecEnv | None = None) -> dict[str, np.ndarray]:
    """Roll out `policy` (obs (N, D) -> action (N, A)) for one full episode per seed, terminations ignored.

    Returns per-episode arrays (in seed order) `success_once`, `success_at_end` (bool) and `return`.
    """
    own = envs is None
    if own:
        envs = StateVecEnv(env_id, control_mode, reward_mode, sim_backend, num_envs, seed=0)
    n = envs.num_envs
    once, end, ret = [], [], []
    bar = tqdm(total=len(seeds), desc="eval", disable=not progress, leave=False)
    try:
        for start in range(0, len(seeds), n):
            chunk = list(seeds[start:start + n])
            padded = chunk + [chunk[-1]] * (n - len(chunk))  # fill idle envs; their results are dropped
            obs = envs.reset(padded)
            s_once = torch.zeros(n, dtype=torch.bool)
            total = torch.zeros(n)
            success = torch.zeros(n, dtype=torch.bool)
            for _ in range(envs.max_episode_steps):
                action = torch.as_tensor(policy(obs.cpu().numpy()), dtype=torch.float32)
                obs, _, reward, success, _ = envs.step(action.to(obs.device))
                success = success.cpu()
                s_once |= success
                total += reward.cpu()
            k = len(chunk)
            once.append(s_once[:k].numpy())
            end.append(success[:k].numpy())
            ret.append(total[:k].numpy())
            bar.update(k)
    finally:
        bar.close()
        if own:
            envs.close()
    return {"success_once": np.concatenate(once), "success_at_end": np.concatenate(end),
            "return": np.concatenate(ret)}
