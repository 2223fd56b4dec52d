"""Tiny real inputs for the online-training tests: a ManiSkill dataset and an untrained FM checkpoint."""

from pathlib import Path

import numpy as np
import torch

EPISODE_LENGTH = 8


def env_config(**kw):
    from lerobot_flowmpc.envs.configuration_maniskill import ManiSkillEnvConfig

    return ManiSkillEnvConfig(obs_mode="state", episode_length=EPISODE_LENGTH, sim_backend="cpu", **kw)


def make_env_dataset(root: Path, n_episodes: int = 2, seed: int = 0, repo_id: str = "local/online_tiny"):
    """Random-action PickCube episodes recorded through LeRobot's writer API (features as collect_demos)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_flowmpc.envs.maniskill import make_single_env

    cfg = env_config()
    env = make_single_env(cfg)
    d_s, d_a = cfg.agent_pos_dim, cfg.action_dim
    features = {
        "observation.state": {"dtype": "float32", "shape": (d_s,), "names": None},
        "action": {"dtype": "float32", "shape": (d_a,), "names": None},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
    }
    ds = LeRobotDataset.create(repo_id=repo_id, fps=cfg.fps, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(seed)
    for ep in range(n_episodes):
        obs, _ = env.reset(seed=seed + ep)
        for t in range(EPISODE_LENGTH):
            action = rng.uniform(-1, 1, d_a).astype(np.float32)
            nxt, reward, term, trunc, info = env.step(action)
            done = t == EPISODE_LENGTH - 1
            ds.add_frame({
                "observation.state": obs["agent_pos"].astype(np.float32),
                "action": action,
                "next.reward": np.array([reward], dtype=np.float32),
                "next.done": np.array([done]),
                "next.success": np.array([bool(info["is_success"])]),
                "task": cfg.task_description,
            })
            obs = nxt
        ds.save_episode()
    ds.finalize()
    env.close()
    return ds


def make_fm_checkpoint(out_dir: Path, dataset, seed: int = 0) -> Path:
    """An untrained tiny flow_matching checkpoint with the dataset's normalization (LeRobot format)."""
    from lerobot.policies import make_policy, make_pre_post_processors

    from lerobot_flowmpc.policies.flow_matching.configuration_flow_matching import FlowMatchingConfig

    torch.manual_seed(seed)
    cfg = FlowMatchingConfig(horizon=4, n_action_steps=2, n_obs_steps=2, down_dims=(16, 32), n_groups=4,
                             time_embed_dim=16, num_inference_steps=2, device="cpu", push_to_hub=False)
    policy = make_policy(cfg, ds_meta=dataset.meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=dataset.meta.stats)
    for obj in (policy, pre, post):
        obj.save_pretrained(out_dir)
    return out_dir


TINY_FLOWMPC = [
    "--policy.type=flowmpc", "--policy.hidden_dim=32", "--policy.num_q=2", "--policy.num_samples=16",
    "--policy.num_fm_samples=4", "--policy.iterations=1", "--policy.num_elites=4", "--policy.device=cpu",
    "--policy.push_to_hub=false",
]
