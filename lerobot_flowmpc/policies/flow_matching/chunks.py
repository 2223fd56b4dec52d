"""Tensor helpers of the FM policy: observation windows fitted to ``n_obs_steps`` and copy-padded action
chunks."""

import torch
from torch import Tensor


def fit_obs_steps(x: Tensor, n_obs_steps: int) -> Tensor:
    """(B, T, ...) -> (B, n_obs_steps, ...): keep the last frames, or repeat the first frame if T is short.

    Repeating the oldest frame is what the rollout queues do at the start of an episode.
    """
    steps = x.shape[1]
    if steps >= n_obs_steps:
        return x[:, steps - n_obs_steps :]
    pad = x[:, :1].expand(-1, n_obs_steps - steps, *x.shape[2:])  # (B, n_obs_steps - T, ...)
    return torch.cat([pad, x], dim=1)  # (B, n_obs_steps, ...)


def repeat_last_valid(actions: Tensor, is_pad: Tensor) -> Tensor:
    """Replace padded steps of (B, horizon, A) chunks by the last valid step before them (copy padding).

    The U-Net mixes time steps, so padded values in x_t would leak into the loss of valid steps; with copy
    padding the loss depends on valid actions only (LeRobot's datasets already pad by copying).
    """
    steps = torch.arange(actions.shape[1], device=actions.device).expand_as(is_pad)  # (B, horizon)
    last_valid = torch.where(is_pad, torch.zeros_like(steps), steps).cummax(dim=1).values  # (B, horizon)
    return actions.gather(1, last_valid.unsqueeze(-1).expand_as(actions))  # (B, horizon, A)
