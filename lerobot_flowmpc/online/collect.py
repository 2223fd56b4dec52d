"""Collection for online training: which keys the replay holds, the env/policy feature check, exploration
noise on executed actions, and ``rollout`` batches split into replay episodes."""

import numpy as np
import torch

from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, DONE, OBS_PREFIX, REWARD, SUCCESS

from lerobot_flowmpc.online.replay import IMAGE_PREFIX


def replay_keys(policy_cfg: PreTrainedConfig, ds_features: dict) -> list[str]:
    """The policy's observation keys, the action, reward and done, and success when the dataset has it."""
    keys = [k for k in policy_cfg.input_features if k.startswith(OBS_PREFIX)]
    keys += [ACTION, REWARD, DONE]
    if SUCCESS in ds_features:
        keys.append(SUCCESS)
    return keys


def check_env_features(policy_cfg: PreTrainedConfig, env_cfg: EnvConfig) -> None:
    """One-line error when the env does not produce an input of the policy, or in another shape."""
    fmap = env_cfg.features_map
    env_keys = {fmap[k]: ft for k, ft in env_cfg.features.items() if k in fmap}
    for key, ft in policy_cfg.input_features.items():
        if key not in env_keys:
            raise SystemExit(
                f"the env does not produce '{key}' that the policy needs (env gives {sorted(env_keys)}): "
                "set --env.obs_mode/--env.privileged_state to match the dataset the policy was trained on"
            )
        env_shape = tuple(env_keys[key].shape)
        if key.startswith(IMAGE_PREFIX):
            env_shape = (env_shape[2], env_shape[0], env_shape[1])  # env HWC -> policy CHW
        if env_shape != tuple(ft.shape):
            raise SystemExit(
                f"'{key}' has shape {env_shape} in the env but {tuple(ft.shape)} in the policy: match "
                "--env.camera_width/--env.camera_height/--env.obs_mode to the dataset"
            )


class NoisyPostprocessor:
    """Postprocessor wrapper adding clipped Gaussian exploration noise (env units) with a seeded generator."""

    def __init__(self, post, std: float, generator: torch.Generator):
        self.post, self.std, self.generator = post, std, generator

    def __call__(self, action):
        action = self.post(action)
        if self.std > 0:
            noise = torch.randn(action.shape, generator=self.generator) * self.std  # (B, A)
            action = (action + noise.to(action.device, action.dtype)).clamp(-1.0, 1.0)
        return action


def episodes_from_collection(data: dict, keys: list[str]) -> list[dict[str, np.ndarray]]:
    """Split one ``rollout(return_observations=True)`` batch into per-env episodes in replay layout."""
    done = data["done"]  # (B, T)
    obs = data["observation"]  # {key: (B, T+1, ...)}
    episodes = []
    for b in range(done.shape[0]):
        t_end = int(done[b].int().argmax()) + 1 if bool(done[b].any()) else done.shape[1]
        ep: dict[str, np.ndarray] = {}
        for key in keys:
            if key.startswith(OBS_PREFIX):
                if key not in obs:
                    raise SystemExit(f"the env's observations lack '{key}'; got {sorted(obs)}")
                v = obs[key][b, :t_end]
                if key.startswith(IMAGE_PREFIX):
                    v = (v.movedim(-3, -1) * 255.0).round().clamp(0, 255).to(torch.uint8)  # (T, H, W, C)
                else:
                    v = v.float()
                ep[key] = v.numpy()
        ep[ACTION] = data[ACTION][b, :t_end].float().numpy()  # (T, A) executed env actions
        ep[REWARD] = data["reward"][b, :t_end].float().numpy()  # (T,)
        last = np.zeros(t_end, dtype=bool)
        last[-1] = True
        ep[DONE] = last
        if SUCCESS in keys:
            ep[SUCCESS] = data["success"][b, :t_end].bool().numpy()
        episodes.append(ep)
    return episodes
