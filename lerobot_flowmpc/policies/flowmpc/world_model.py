"""World models for FlowMPC (paper sections "TD-MPC2 Adaptations" and "Training Objectives").

Two variants share one interface used by the planner:
  ``encode(x) -> z``, ``next(z, a) -> z'``, ``reward(z, a) -> logit``, ``q(z, a) -> (num_q, ...)``,
  ``pi(z) -> a`` and ``update()`` (EMA of the target networks).

- ``StateWorldModel``: z == x = [s, z_viz]; the dynamics head predicts x_{t+1} from (x_t, a_t) directly,
  trained on one-step transitions (x_t, a_t, r_t, x_{t+1}).
- ``LatentWorldModel``: TD-MPC2-style encoder x -> z (SimNorm latent), dynamics unrolled over H steps,
  consistency loss to target-encoded next latents, per-step weights rho^t.

Actions are normalized to [-1, 1]. Rewards are in [0, 1] (binary in the paper; ManiSkill's normalized_dense
works too); the reward head outputs a logit trained with BCE.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from lerobot_flowmpc.layers import MLPEnsemble, lerp_parameters_, mlp


class SimNorm(nn.Module):
    """Simplicial normalization (TD-MPC2): softmax over consecutive groups of ``group`` features."""

    def __init__(self, group: int = 8):
        super().__init__()
        self.group = group

    def forward(self, x: Tensor) -> Tensor:
        shape = x.shape
        x = x.reshape(*shape[:-1], shape[-1] // self.group, self.group)  # (..., L/g, g)
        return F.softmax(x, dim=-1).reshape(shape)  # (..., L)


def q_ensemble(num_q: int, in_dim: int, hidden_dim: int, num_layers: int) -> MLPEnsemble:
    """``num_q`` Q heads ``mlp(in_dim, [hidden_dim] * num_layers, 1, nn.Mish, layer_norm=True)`` batched:
    (..., in_dim) -> (num_q, ..., 1). Loads checkpoints written before it was an ``MLPEnsemble`` too."""
    ens = MLPEnsemble(num_q, in_dim, [hidden_dim] * num_layers, 1, nn.Mish, layer_norm=True)
    ens.register_load_state_dict_pre_hook(_upgrade_stacked_q_keys)
    return ens


def _upgrade_stacked_q_keys(module: MLPEnsemble, state_dict: dict, prefix: str, *_) -> None:
    """Rename the Q-ensemble tensors of checkpoints saved before 2026-12-16 (``weights.<i>`` (Q, in, out),
    ``biases.<i>`` (Q, out), ``ln_weights.<i>``, ``ln_biases.<i>`` (Q, H)) to the ``MLPEnsemble`` layout
    (``<3i>.weight`` / ``.bias``, LayerNorm ``<3i+1>``, each bias (Q, 1, out)), in place; the numbers are the
    same."""
    renames = {"weights": (0, "weight"), "biases": (0, "bias"), "ln_weights": (1, "weight"),
               "ln_biases": (1, "bias")}
    for old in [k for k in state_dict if k.startswith(prefix) and k[len(prefix):].split(".")[0] in renames]:
        group, i = old[len(prefix):].split(".")
        offset, name = renames[group]
        value = state_dict.pop(old)
        new = f"{prefix}{3 * int(i) + offset}.{name}"
        state_dict[new] = value if group == "weights" else value.unsqueeze(1)  # (Q, out) -> (Q, 1, out)


@dataclass
class WorldModelLossWeights:
    """Loss coefficients (the paper gives none; TD-MPC2's consistency/reward/value defaults)."""

    dynamics: float = 20.0
    reward: float = 0.1
    value: float = 0.1
    bc: float = 0.5


def _masked_step_mean(loss: Tensor, mask: Tensor) -> Tensor:
    """Mean over the batch of valid entries, per step: (B, T), (B, T) -> (T,)."""
    mask = mask.to(loss.dtype)
    return (loss * mask).sum(0) / mask.sum(0).clamp_min(1.0)


class _WorldModelBase(nn.Module):
    """Reward, Q-ensemble and pi_BC heads over a model state z of size ``z_dim`` plus shared losses."""

    def __init__(
        self,
        z_dim: int,
        action_dim: int,
        hidden_dim: int,
        num_layers: int,
        num_q: int,
        gamma: float,
        tau: float,
        rho: float,
        loss_weights: WorldModelLossWeights | None = None,
    ):
        super().__init__()
        self.z_dim, self.action_dim = z_dim, action_dim
        self.gamma, self.tau, self.rho = gamma, tau, rho
        self.loss_weights = loss_weights or WorldModelLossWeights()
        hidden = [hidden_dim] * num_layers
        self._reward = mlp(z_dim + action_dim, hidden, 1, nn.Mish, layer_norm=True)
        self._pi = mlp(z_dim, hidden, action_dim, nn.Mish, layer_norm=True)
        self._q = q_ensemble(num_q, z_dim + action_dim, hidden_dim, num_layers)
        self._q_target = copy.deepcopy(self._q).requires_grad_(False)
        self.num_q = num_q

    # ---- planner interface -------------------------------------------------------------------
    def reward(self, z: Tensor, a: Tensor) -> Tensor:
        """Reward logit r_hat = f_rew(x_t, a_t) (paper eq. for r_hat_t); (..., Z), (..., A) -> (...)."""
        return self._reward(torch.cat([z, a], -1)).squeeze(-1)  # (...)

    def q(self, z: Tensor, a: Tensor, target: bool = False) -> Tensor:
        """Q_i(z, a) for every head: (..., Z), (..., A) -> (num_q, ...)."""
        net = self._q_target if target else self._q
        return net(torch.cat([z, a], -1)).squeeze(-1)  # (Q, ..., 1) -> (Q, ...)

    def pi(self, z: Tensor) -> Tensor:
        """Behaviour-cloning action a_hat = pi_BC(x_t), in [-1, 1]; (..., Z) -> (..., A)."""
        return torch.tanh(self._pi(z))

    def q_parameters(self) -> list[nn.Parameter]:
        """The Q heads' own parameters (not their EMA targets), for fine-tuning Q alone."""
        return list(self._q.parameters())

    @torch.no_grad()
    def update(self) -> None:
        """EMA of the target networks: theta_targ <- (1 - tau) theta_targ + tau theta."""
        for online, target in self._target_pairs():
            lerp_parameters_(target, online, self.tau)

    @torch.no_grad()
    def sync_q_targets(self) -> None:
        """Set the target Q heads to the Q heads (after refitting them outside TD training); a latent model's
        target encoder is left as it is."""
        self._q_target.load_state_dict(self._q.state_dict())

    def _target_pairs(self) -> list[tuple[nn.Module, nn.Module]]:
        return [(self._q, self._q_target)]

    def target_encode(self, x: Tensor) -> Tensor:
        raise NotImplementedError

    def encode(self, x: Tensor) -> Tensor:
        raise NotImplementedError

    def next(self, z: Tensor, a: Tensor) -> Tensor:
        raise NotImplementedError

    # ---- training ---------------------------------------------------------------------------
    @torch.no_grad()
    def td_target(self, x_next: Tensor, reward: Tensor, done: Tensor) -> Tensor:
        """y_t = r_t + gamma (1 - done_t) min_i Q_targ,i(x_{t+1}, pi_BC(x_{t+1})) (paper eq. for y_t).

        The minimum is over the whole target ensemble, as the paper states (TD-MPC2 takes 2 random heads).
        x_next (..., Dx), reward (...), done (...) bool -> (...).
        """
        z_next = self.target_encode(x_next)  # (..., Z)
        a_next = self.pi(z_next)  # (..., A)
        q_next = self.q(z_next, a_next, target=True).min(0).values  # (...)
        return reward + self.gamma * (1.0 - done.to(reward.dtype)) * q_next

    def _unroll(self, x: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Return (z_t for the heads (B, T, Z), predicted next states (B, T, Z), their targets (B, T, Z))."""
        raise NotImplementedError

    def _step_weights(self, horizon: int, device: torch.device, dtype: torch.dtype) -> Tensor:
        return torch.ones(horizon, device=device, dtype=dtype)

    def loss(
        self,
        x: Tensor,
        action: Tensor,
        reward: Tensor,
        done: Tensor,
        valid: Tensor | None = None,
        next_valid: Tensor | None = None,
        value_valid: Tensor | None = None,
    ) -> tuple[Tensor, dict[str, float]]:
        """World-model losses on a slice of T transitions.

        x (B, T+1, Dx) model states, action (B, T, A), reward (B, T) in [0, 1], done (B, T) bool (no bootstrap
        after t), valid (B, T) bool (transition t exists), next_valid (B, T) bool (x_{t+1} is real data).
        Where x_{t+1} is missing the dynamics loss is masked and the TD target stops bootstrapping.
        value_valid (B, T) bool: transitions in the Q loss (default ``valid``; leaving out those without
        x_{t+1} keeps time-limit ends from being learnt as terminal).
        """
        b, t = action.shape[:2]
        if x.shape[1] != t + 1:
            raise ValueError(f"x must hold T+1={t + 1} states for T={t} actions, got shape {tuple(x.shape)}")
        valid = torch.ones(b, t, dtype=torch.bool, device=x.device) if valid is None else valid
        next_valid = torch.ones_like(valid) if next_valid is None else next_valid
        done = done | ~next_valid  # (B, T)
        dyn_mask = valid & next_valid  # (B, T)
        value_valid = valid if value_valid is None else value_valid

        z, z_pred, z_next_target = self._unroll(x, action)  # (B, T, Z) each
        # L_dyn = ||x_hat_{t+1} - x_{t+1}||^2 (state) / consistency to sg(target-encoded z_{t+1}) (latent).
        dyn = (z_pred - z_next_target).pow(2).mean(-1)  # (B, T)
        # L_rew = BCEWithLogits(r_hat_t, r_t).
        rew = F.binary_cross_entropy_with_logits(self.reward(z, action), reward, reduction="none")  # (B, T)
        # L_Q = sum_i ||Q_i(x_t, a_t) - y_t||^2 with the TD target y_t from the target networks.
        y = self.td_target(x[:, 1:], reward, done)  # (B, T)
        q_loss = (self.q(z, action) - y.unsqueeze(0)).pow(2).sum(0)  # (B, T)
        # L_BC = ||pi_BC(x_t) - a_t||^2.
        bc = (self.pi(z) - action).pow(2).mean(-1)  # (B, T)

        w = self._step_weights(t, x.device, x.dtype)  # (T,) rho^t for the latent unroll
        parts = {
            "dynamics": (w * _masked_step_mean(dyn, dyn_mask)).sum() / t,
            "reward": (w * _masked_step_mean(rew, valid)).sum() / t,
            "value": (w * _masked_step_mean(q_loss, value_valid)).sum() / t,
            "bc": (w * _masked_step_mean(bc, valid)).sum() / t,
        }
        lw = self.loss_weights
        total = (
            lw.dynamics * parts["dynamics"]
            + lw.reward * parts["reward"]
            + lw.value * parts["value"]
            + lw.bc * parts["bc"]
        )
        info = {f"{k}_loss": v.item() for k, v in parts.items()}
        info["q_mean"] = self.q(z, action).mean().item()
        return total, info


class StateWorldModel(_WorldModelBase):
    """State-space world model: z = x = [s, z_viz], x_{t+1} = x_t + f_dyn(x_t, a_t) (residual form)."""

    def __init__(self, x_dim: int, action_dim: int, hidden_dim: int = 512, num_layers: int = 2, **kw):
        super().__init__(x_dim, action_dim, hidden_dim, num_layers, **kw)
        self.x_dim = x_dim
        self._dynamics = mlp(x_dim + action_dim, [hidden_dim] * num_layers, x_dim, nn.Mish, layer_norm=True)

    def encode(self, x: Tensor) -> Tensor:
        return x

    def target_encode(self, x: Tensor) -> Tensor:
        return x

    def next(self, z: Tensor, a: Tensor) -> Tensor:
        """x_hat_{t+1} = f_dyn(x_t, a_t) (paper eq.); (..., Dx), (..., A) -> (..., Dx)."""
        return z + self._dynamics(torch.cat([z, a], -1))

    def _unroll(self, x: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        # One-step (teacher-forced) transitions: every x_t is real data, no learned encoder.
        z = x[:, :-1]  # (B, T, Dx)
        return z, self.next(z, action), x[:, 1:]


class LatentWorldModel(_WorldModelBase):
    """TD-MPC2-style latent world model: z = h(x) (SimNorm), z_{t+1} = d(z_t, a_t), unrolled over H."""

    def __init__(
        self,
        x_dim: int,
        action_dim: int,
        hidden_dim: int = 384,
        num_layers: int = 2,
        latent_dim: int = 128,
        simnorm_dim: int = 8,
        **kw,
    ):
        if latent_dim % simnorm_dim:
            raise ValueError(f"latent_dim={latent_dim} must be divisible by simnorm_dim={simnorm_dim}")
        super().__init__(latent_dim, action_dim, hidden_dim, num_layers, **kw)
        self.x_dim = x_dim
        hidden = [hidden_dim] * num_layers
        self._encoder = mlp(
            x_dim, hidden, latent_dim, nn.Mish, layer_norm=True, out_act=SimNorm(simnorm_dim)
        )
        self._encoder_target = copy.deepcopy(self._encoder).requires_grad_(False)
        self._dynamics = mlp(
            latent_dim + action_dim, hidden, latent_dim, nn.Mish, layer_norm=True,
            out_act=SimNorm(simnorm_dim)
        )

    def _target_pairs(self) -> list[tuple[nn.Module, nn.Module]]:
        return [(self._q, self._q_target), (self._encoder, self._encoder_target)]

    def encode(self, x: Tensor) -> Tensor:
        """z_t = h(x_t); (..., Dx) -> (..., Z)."""
        return self._encoder(x)

    @torch.no_grad()
    def target_encode(self, x: Tensor) -> Tensor:
        return self._encoder_target(x)

    def next(self, z: Tensor, a: Tensor) -> Tensor:
        """z_{t+1} = d(z_t, a_t); (..., Z), (..., A) -> (..., Z)."""
        return self._dynamics(torch.cat([z, a], -1))

    def _unroll(self, x: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        # Multi-step unroll from the encoded first state; the heads see the predicted latents (TD-MPC2).
        z = self.encode(x[:, 0])  # (B, Z)
        zs, preds = [z], []
        for t in range(action.shape[1]):
            z = self.next(z, action[:, t])  # (B, Z)
            preds.append(z)
            zs.append(z)
        z_heads = torch.stack(zs[:-1], 1)  # (B, T, Z)
        z_pred = torch.stack(preds, 1)  # (B, T, Z)
        return z_heads, z_pred, self.target_encode(x[:, 1:])  # (B, T, Z) x 3

    def _step_weights(self, horizon: int, device: torch.device, dtype: torch.dtype) -> Tensor:
        # rho^t down-weighting over the unroll (TD-MPC2).
        return self.rho ** torch.arange(horizon, device=device, dtype=dtype)  # (T,)


WorldModel = StateWorldModel | LatentWorldModel
