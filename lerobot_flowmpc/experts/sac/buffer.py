"""Circular replay of SAC transitions on the training device."""

from __future__ import annotations

import torch
from torch import Tensor


class TransitionBuffer:
    """Circular buffer of SAC transitions (obs, action, reward, next_obs, stop_bootstrap) as torch tensors on
    the training device (the online FlowMPC replay of whole episodes is `online.replay.ReplayBuffer`)."""

    def __init__(self, capacity: int, obs_dim: int, action_dim: int, device: torch.device):
        self.capacity = capacity
        self.device = device
        self.data = {
            "obs": torch.zeros(capacity, obs_dim, device=device),
            "next_obs": torch.zeros(capacity, obs_dim, device=device),
            "action": torch.zeros(capacity, action_dim, device=device),
            "reward": torch.zeros(capacity, device=device),
            "stop_bootstrap": torch.zeros(capacity, device=device),
        }
        self.pos = 0
        self.size = 0

    def add(self, **batch: Tensor) -> None:
        """Add N transitions (each tensor has leading dim N)."""
        n = batch["obs"].shape[0]
        idx = (torch.arange(n, device=self.device) + self.pos) % self.capacity
        for key, buf in self.data.items():
            buf[idx] = batch[key].to(self.device, buf.dtype)
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, batch_size: int, generator: torch.Generator) -> dict[str, Tensor]:
        idx = torch.randint(0, self.size, (batch_size,), generator=generator, device=generator.device)
        idx = idx.to(self.device)
        return {key: buf[idx] for key, buf in self.data.items()}

    def state_tensors(self) -> dict[str, Tensor]:
        """The filled part in insertion order (oldest first), for saving."""
        order = torch.arange(self.size) if self.size < self.capacity else (
            torch.arange(self.capacity) + self.pos) % self.capacity
        return {f"replay.{k}": v[order.to(self.device)].cpu().contiguous() for k, v in self.data.items()}

    def load_state_tensors(self, tensors: dict[str, Tensor]) -> None:
        n = tensors["replay.obs"].shape[0]
        keep = min(n, self.capacity)
        for key, buf in self.data.items():
            buf[:keep] = tensors[f"replay.{key}"][n - keep:].to(self.device)
        self.size = keep
        self.pos = keep % self.capacity
