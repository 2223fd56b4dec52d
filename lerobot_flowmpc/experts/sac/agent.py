"""The SAC learner: networks, target critics, entropy temperature, optimizers and one gradient step."""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor, nn

from lerobot_flowmpc.layers import lerp_parameters_

from .config import SACConfig
from .networks import CriticEnsemble, RunningMeanStd, TanhGaussianActor


class SACAgent(nn.Module):
    """Actor, critic ensemble, target critics, entropy temperature and observation normalizer."""

    def __init__(self, cfg: SACConfig, obs_dim: int, action_dim: int, action_low: np.ndarray,
                 action_high: np.ndarray):
        super().__init__()
        self.cfg = cfg
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.obs_rms = RunningMeanStd(obs_dim, cfg.obs_norm)
        self.actor = TanhGaussianActor(obs_dim, action_dim, cfg.hidden_dims, cfg.log_std_min,
                                       cfg.log_std_max, action_low, action_high)
        self.critic = CriticEnsemble(obs_dim, action_dim, cfg.hidden_dims, cfg.num_q, cfg.critic_layer_norm)
        self.critic_target = CriticEnsemble(obs_dim, action_dim, cfg.hidden_dims, cfg.num_q,
                                            cfg.critic_layer_norm)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.tensor(math.log(cfg.init_alpha)))
        self.target_entropy = cfg.target_entropy_per_dim * action_dim
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.alpha_lr)
        self.num_updates = 0

    @torch.no_grad()
    def act(self, obs: Tensor, deterministic: bool, generator: torch.Generator | None = None) -> Tensor:
        """Raw env observations (B, D) -> actions (B, A) in the env's action bounds."""
        x = self.obs_rms(obs)
        if deterministic:
            return self.actor.deterministic(x)
        return self.actor.sample(x, generator)[0]

    def update(self, batch: dict[str, Tensor], generator: torch.Generator | None = None) -> dict[str, float]:
        """One SAC gradient step on a replay minibatch; returns scalar diagnostics."""
        cfg = self.cfg
        obs, next_obs = self.obs_rms(batch["obs"]), self.obs_rms(batch["next_obs"])
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            next_action, next_logp = self.actor.sample(next_obs, generator)
            # Soft Bellman target (SAC eq. 3/5) with the min over the target ensemble (clipped double Q).
            next_q = self.critic_target(next_obs, next_action).min(0).values - alpha * next_logp  # (B,)
            target = batch["reward"] + cfg.gamma * (1.0 - batch["stop_bootstrap"]) * next_q  # (B,)
        q = self.critic(obs, batch["action"])  # (num_q, B)
        critic_loss = (q - target.unsqueeze(0)).pow(2).mean(1).sum()  # SAC eq. 5, summed over the ensemble
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        self.num_updates += 1
        out = {"critic_loss": float(critic_loss.detach()), "q_mean": float(q.mean().detach())}

        if self.num_updates % cfg.actor_update_every == 0:
            action, logp = self.actor.sample(obs, generator)
            self.critic.requires_grad_(False)
            q_pi = self.critic(obs, action).min(0).values  # (B,)
            self.critic.requires_grad_(True)
            actor_loss = (alpha * logp - q_pi).mean()  # SAC eq. 7
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            self.actor_opt.step()
            alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()  # SAC eq. 18
            self.alpha_opt.zero_grad(set_to_none=True)
            alpha_loss.backward()
            self.alpha_opt.step()
            out.update(actor_loss=float(actor_loss.detach()), alpha=float(alpha),
                       entropy=float(-logp.mean().detach()))

        if self.num_updates % cfg.target_update_every == 0:
            lerp_parameters_(self.critic_target, self.critic, cfg.tau)  # EMA: p_t <- p_t + tau * (p - p_t)
        return out

    def optimizer_tensors(self) -> dict[str, Tensor]:
        """Adam moments and step counts of all optimizers, flattened for safetensors."""
        out: dict[str, Tensor] = {}
        for name, opt in (("actor_opt", self.actor_opt), ("critic_opt", self.critic_opt),
                          ("alpha_opt", self.alpha_opt)):
            for idx, state in opt.state_dict()["state"].items():
                for key, value in state.items():
                    out[f"{name}.{idx}.{key}"] = torch.as_tensor(value).detach().clone().cpu()
        return out

    def load_optimizer_tensors(self, tensors: dict[str, Tensor]) -> None:
        for name, opt in (("actor_opt", self.actor_opt), ("critic_opt", self.critic_opt),
                          ("alpha_opt", self.alpha_opt)):
            sd = opt.state_dict()
            state: dict[int, dict[str, Tensor]] = {}
            for key, value in tensors.items():
                prefix, idx, sub = key.split(".", 2)
                if prefix == name:
                    state.setdefault(int(idx), {})[sub] = value
            sd["state"] = state
            opt.load_state_dict(sd)
