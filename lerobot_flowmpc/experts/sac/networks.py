"""SAC's networks: tanh-squashed Gaussian actor, critic ensemble (``layers.MLPEnsemble``), running observation
statistics."""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor, nn

from lerobot_flowmpc.layers import MLPEnsemble, mlp


class CriticEnsemble(nn.Module):
    """``num_q`` Q networks Q_i(s, a) (Linear -> [LayerNorm] -> ReLU per width), evaluated together."""

    def __init__(self, obs_dim: int, action_dim: int, hidden_dims: tuple[int, ...], num_q: int,
                 layer_norm: bool):
        super().__init__()
        self.num_q = num_q
        self.net = MLPEnsemble(num_q, obs_dim + action_dim, hidden_dims, 1, nn.ReLU, layer_norm)

    def forward(self, obs: Tensor, action: Tensor) -> Tensor:
        """obs (B, D), action (B, A) -> Q values (num_q, B)."""
        x = torch.cat([obs, action], dim=-1)  # (B, D + A)
        return self.net(x).squeeze(-1)  # (num_q, B, 1) -> (num_q, B)


class TanhGaussianActor(nn.Module):
    """pi(a|s) = scale * tanh(u) + bias with u ~ N(mu(s), sigma(s)^2)."""

    def __init__(self, obs_dim: int, action_dim: int, hidden_dims: tuple[int, ...], log_std_min: float,
                 log_std_max: float, action_low: np.ndarray, action_high: np.ndarray):
        super().__init__()
        self.net = mlp(obs_dim, hidden_dims, 2 * action_dim)  # Linear -> ReLU per width
        self.action_dim = action_dim
        self.log_std_min = log_std_min
        self.log_std_max = log_std_max
        low = torch.as_tensor(action_low, dtype=torch.float32)
        high = torch.as_tensor(action_high, dtype=torch.float32)
        self.register_buffer("action_scale", (high - low) / 2.0)
        self.register_buffer("action_bias", (high + low) / 2.0)

    def _dist_params(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        mean, log_std = self.net(obs).chunk(2, dim=-1)  # (B, 2A) -> 2 x (B, A)
        # Smooth squashing of log_std into [log_std_min, log_std_max].
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (torch.tanh(log_std) + 1)
        return mean, log_std

    def deterministic(self, obs: Tensor) -> Tensor:
        """Mean action scale * tanh(mu(s)) + bias: (B, D) -> (B, A)."""
        mean, _ = self._dist_params(obs)
        return torch.tanh(mean) * self.action_scale + self.action_bias

    def sample(self, obs: Tensor, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """Reparameterised sample and its log-probability: (B, D) -> action (B, A), log_prob (B,)."""
        mean, log_std = self._dist_params(obs)
        std = log_std.exp()
        eps = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
        u = mean + std * eps  # (B, A)
        y = torch.tanh(u)
        gauss_logp = -0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)  # log N(u; mean, std), (B, A)
        # Change of variables for a = scale * tanh(u) + bias (SAC paper, appendix C, eq. 21);
        # log(1 - tanh(u)^2) = 2 * (log 2 - u - softplus(-2u)) is the numerically stable form.
        log_det = torch.log(self.action_scale) + 2.0 * (math.log(2.0) - u - nn.functional.softplus(-2.0 * u))
        log_prob = (gauss_logp - log_det).sum(-1)  # (B, A) -> (B,)
        return y * self.action_scale + self.action_bias, log_prob


class RunningMeanStd(nn.Module):
    """Running mean/variance of observations (parallel update formula); identity until `enabled`."""

    def __init__(self, dim: int, enabled: bool):
        super().__init__()
        self.enabled = enabled
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("var", torch.ones(dim))
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))

    @torch.no_grad()
    def update(self, x: Tensor) -> None:
        if not self.enabled:
            return
        x = x.to(self.mean.dtype)
        batch_mean, batch_var, n = x.mean(0), x.var(0, unbiased=False), x.shape[0]
        total = self.count + n
        delta = batch_mean - self.mean
        w = float(n / total)
        self.mean += delta * w
        self.var.copy_(self.var * (1 - w) + batch_var * w + delta.pow(2) * w * (1 - w))
        self.count.copy_(total)

    def forward(self, x: Tensor) -> Tensor:
        if not self.enabled:
            return x
        return ((x - self.mean) / torch.sqrt(self.var + 1e-8)).clamp(-10.0, 10.0)
