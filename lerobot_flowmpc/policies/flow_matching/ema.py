"""Exponential moving average (EMA) of the FM policy's networks, the weights it samples with when
``ema_decay > 0`` (as Diffusion Policy, Chi et al. 2023, samples with an EMA of its weights)."""

import copy

import torch
from torch import nn

from lerobot_flowmpc import compat
from lerobot_flowmpc.layers import lerp_parameters_


def has_saved_ema(pretrained_name_or_path) -> bool:
    """Whether a flow_matching checkpoint holds an EMA of its weights (its config.json's ema_decay > 0)."""
    return getattr(compat.read_policy_config(pretrained_name_or_path), "ema_decay", 0.0) > 0


class WeightsEMA(nn.Module):
    """Averaged copies of named networks, updated after each optimizer step:

        theta_ema <- d_n * theta_ema + (1 - d_n) * theta,   d_n = min(decay, (1 + n) / (10 + n))

    with n the number of updates so far (saved with the weights, so a resumed run continues the warm-up).
    The warm-up keeps the first updates from averaging in the random initial weights for ~1 / (1 - decay)
    steps. Buffers (e.g. BatchNorm statistics) are copied, not averaged.
    """

    def __init__(self, modules: dict[str, nn.Module], decay: float):
        super().__init__()
        if not 0.0 < decay < 1.0:
            raise ValueError(f"EMA decay must be in (0, 1), got {decay}.")
        self.decay = decay
        self.copies = nn.ModuleDict({k: copy.deepcopy(m).requires_grad_(False) for k, m in modules.items()})
        device = next(next(iter(modules.values())).parameters()).device
        self.register_buffer("num_updates", torch.zeros((), dtype=torch.long, device=device))

    def current_decay(self) -> float:
        """d_n of the next update."""
        n = int(self.num_updates)
        return min(self.decay, (1 + n) / (10 + n))

    @torch.no_grad()
    def update(self, modules: dict[str, nn.Module]) -> None:
        """One EMA step towards ``modules`` (the same names and architectures as at construction)."""
        if set(modules) != set(self.copies):
            raise ValueError(f"EMA of {sorted(self.copies)} updated from {sorted(modules)}.")
        weight = 1.0 - self.current_decay()
        for name, module in modules.items():
            lerp_parameters_(self.copies[name], module, weight)
            for b, b_ema in zip(module.buffers(), self.copies[name].buffers(), strict=True):
                b_ema.copy_(b)
        self.num_updates += 1

    def __getitem__(self, name: str) -> nn.Module:
        return self.copies[name]
