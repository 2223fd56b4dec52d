"""Collection for online training: which keys the replay holds, exploration noise on executed actions, and
``rollout`` batches split into replay episodes."""

import numpy as np
import torch

from lerobot.configs.policies import PreTrainedConfig
from lerobot.utils.constants import ACTION, DONE, OBS_PREFIX, REWARD, SUCCESS

from lerobot_flowmpc.online.replay import IMAGE_PREFIX, latent_from_images
from lerobot_flowmpc.policies.flowmpc.latent_cache import FM_LATENT


def replay_keys(policy_cfg: PreTrainedConfig, ds_features: dict, latent: bool = False) -> list[str]:
    """The policy's observation keys (with ``latent``: the FM latent instead of the images), the action,
    reward and done, and success when the dataset has it."""
    keys = [k for k in policy_cfg.input_features if k.startswith(OBS_PREFIX)]
    if latent:
        keys = [k for k in keys if not k.startswith(IMAGE_PREFIX)] + [FM_LATENT]
    keys += [ACTION, REWARD, DONE]
    if SUCCESS in ds_features:
        keys.append(SUCCESS)
    return keys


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


def episodes_from_collection(
    data: dict, keys: list[str], image_keys: list[str] = (), encode=None
) -> list[dict[str, np.ndarray]]:
    """Split one ``rollout(return_observations=True)`` batch into per-env episodes in replay layout; an
    ``observation.fm_latent`` key is the ``image_keys`` frames encoded once by ``encode``
    (``latent_from_images``)."""
    if FM_LATENT in keys:
        with_images = [k for k in keys if k != FM_LATENT] + list(image_keys)
        episodes = episodes_from_collection(data, with_images)
        for ep in episodes:
            ep[FM_LATENT] = latent_from_images(ep, list(image_keys), encode)  # (T, viz_dim)
            for k in image_keys:
                del ep[k]
        return episodes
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
