"""Soft Actor-Critic expert on ManiSkill's privileged flat state (the paper's demonstration expert).

SAC (Haarnoja et al., 2018, arXiv:1812.05905): tanh-squashed Gaussian actor, an ensemble of Q critics with
EMA targets, and automatic entropy tuning. The policy input is exactly ManiSkill's flat ``obs_mode="state"``
vector, so a trained model also acts from ``observation.environment_state`` of the ``maniskill`` env.

Checkpoint folder layout (written to a temporary folder, then renamed into place):
- ``model.safetensors``: actor, critics, target critics, ``log_alpha`` and observation statistics.
- ``training_state.safetensors``: optimizer moments, replay buffer contents, random generator state.
- ``sac.json``: the config, env dimensions/bounds and step counters.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import Tensor, nn
from tqdm import tqdm

CHECKPOINT_FORMAT = "lerobot_flowmpc.sac/1"
MODEL_FILE = "model.safetensors"
TRAIN_STATE_FILE = "training_state.safetensors"
META_FILE = "sac.json"
# Config fields that must agree between a checkpoint and a resumed run (they fix the env or the network).
IDENTITY_FIELDS = (
    "env_id", "control_mode", "reward_mode", "hidden_dims", "num_q", "critic_layer_norm", "obs_norm",
)


@dataclass
class SACConfig:
    """Everything a SAC training run needs.

    Defaults follow ManiSkill 3's state-based SAC baseline (examples/baselines/sac: gamma 0.8, tau 0.005,
    learning rates 3e-4, 3x256 MLPs with LayerNorm critics, log-std in [-5, 2], target update every 2
    gradient steps, always bootstrap at time limits) except the batch (256 instead of 4096, sized for a CPU)
    and the initial temperature (0.2 instead of 1.0, so short CPU runs are not spent shrinking alpha).
    """

    # ManiSkill task id (registered by `mani_skill.envs`).
    env_id: str = "PickCube-v1"
    # ManiSkill controller; the team default is the 4-D end-effector delta position controller.
    control_mode: str = "pd_ee_delta_pos"
    # ManiSkill reward mode used for learning (dense shaping; success is still the env's binary flag).
    reward_mode: str = "normalized_dense"
    # Simulation backend: "cpu" (one env per ManiSkill instance, stepped in a loop) or "gpu" (physx_cuda).
    sim_backend: str = "cpu"
    # Number of parallel training envs.
    num_envs: int = 1
    # Total environment steps (summed over envs) to train for.
    total_steps: int = 100_000
    # Wall-clock budget in seconds for this invocation (0: none); training stops early, then evaluates/saves.
    time_limit_s: float = 0.0
    # Random seed for networks, exploration and env resets.
    seed: int = 0
    # Output folder: checkpoints, metrics.jsonl.
    output_dir: str = "outputs/sac"
    # Continue from output_dir's last checkpoint (step counters, optimizers and replay buffer).
    resume: bool = False
    # Torch device for networks and replay buffer ("auto" picks cuda when available).
    device: str = "auto"
    # Torch intra-op threads (1 recommended on a shared CPU).
    torch_threads: int = 1
    # Replay buffer capacity in transitions.
    buffer_size: int = 1_000_000
    # Minibatch size per gradient update.
    batch_size: int = 256
    # Env steps collected with uniform random actions before learning starts.
    learning_starts: int = 4_000
    # Gradient updates per environment step (update-to-data ratio).
    utd: float = 0.5
    # Discount factor (ManiSkill's baseline uses 0.8 for its 50-step tasks).
    gamma: float = 0.8
    # Target network EMA rate: theta_target <- tau * theta + (1 - tau) * theta_target.
    tau: float = 0.005
    # Update the target networks every this many gradient updates.
    target_update_every: int = 2
    # Update the actor (and alpha) every this many gradient updates.
    actor_update_every: int = 1
    # Actor learning rate.
    actor_lr: float = 3e-4
    # Critic learning rate.
    critic_lr: float = 3e-4
    # Entropy temperature learning rate.
    alpha_lr: float = 3e-4
    # Initial entropy temperature alpha.
    init_alpha: float = 0.2
    # Target entropy per action dim (target = this * action_dim); -1 is SAC's standard choice.
    target_entropy_per_dim: float = -1.0
    # Hidden layer widths of actor and critics.
    hidden_dims: tuple[int, ...] = (256, 256, 256)
    # Number of Q networks in the critic ensemble (the target takes the min over all of them).
    num_q: int = 2
    # LayerNorm after each critic hidden layer.
    critic_layer_norm: bool = True
    # Lower bound of the actor's log standard deviation.
    log_std_min: float = -5.0
    # Upper bound of the actor's log standard deviation.
    log_std_max: float = 2.0
    # Normalize observations with running mean/std (stats saved in the checkpoint).
    obs_norm: bool = False
    # Evaluate every this many env steps (0: only at the end).
    eval_every: int = 10_000
    # Evaluation episodes per evaluation (deterministic actions, seeds eval_seed .. eval_seed + n - 1).
    eval_episodes: int = 20
    # First evaluation seed (kept away from training seeds).
    eval_seed: int = 1_000_000
    # Save a checkpoint every this many env steps (0: only at evaluations and the end).
    checkpoint_every: int = 10_000
    # Store the replay buffer in the checkpoint so that --resume continues exactly.
    save_replay_buffer: bool = True
    # Show a tqdm progress bar.
    progress: bool = True

    def __post_init__(self) -> None:
        self.hidden_dims = tuple(int(h) for h in self.hidden_dims)
        if self.sim_backend not in ("cpu", "gpu"):
            raise ValueError(f"sim_backend must be 'cpu' or 'gpu', got {self.sim_backend!r}")
        positive = {
            "num_envs": self.num_envs, "total_steps": self.total_steps, "buffer_size": self.buffer_size,
            "batch_size": self.batch_size, "target_update_every": self.target_update_every,
            "actor_update_every": self.actor_update_every, "num_q": self.num_q,
            "torch_threads": self.torch_threads, "eval_episodes": self.eval_episodes,
        }
        for name, value in positive.items():
            if value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        for name in ("learning_starts", "eval_every", "checkpoint_every", "time_limit_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        if self.utd <= 0:
            raise ValueError(f"utd must be > 0, got {self.utd}")
        if self.init_alpha <= 0:
            raise ValueError(f"init_alpha must be > 0, got {self.init_alpha}")
        if not self.hidden_dims or min(self.hidden_dims) < 1:
            raise ValueError(f"hidden_dims must be non-empty positive widths, got {self.hidden_dims}")
        if self.log_std_min >= self.log_std_max:
            raise ValueError(f"log_std_min ({self.log_std_min}) must be < log_std_max ({self.log_std_max})")
        if self.sim_backend == "cpu" and self.device == "cuda" and not torch.cuda.is_available():
            raise ValueError("device='cuda' but CUDA is not available; use --device=cpu")

    def resolved_device(self) -> torch.device:
        """The torch device networks live on."""
        if self.device == "auto":
            return torch.device("cuda" if torch.cuda.is_available() else "cpu")
        return torch.device(self.device)


# ----------------------------------------------------------------------------------------------------------
# Networks
# ----------------------------------------------------------------------------------------------------------


def _mlp(in_dim: int, hidden_dims: tuple[int, ...], out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for h in hidden_dims:
        layers += [nn.Linear(in_dim, h), nn.ReLU()]
        in_dim = h
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


class EnsembleLinear(nn.Module):
    """`num` independent linear layers applied in one batched matmul: (E, B, in) -> (E, B, out)."""

    def __init__(self, num: int, in_dim: int, out_dim: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(num, in_dim, out_dim))
        self.bias = nn.Parameter(torch.zeros(num, 1, out_dim))
        bound = 1.0 / math.sqrt(in_dim)  # same init range as nn.Linear
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: Tensor) -> Tensor:
        return torch.baddbmm(self.bias, x, self.weight)  # (E, B, in) @ (E, in, out) -> (E, B, out)


class EnsembleLayerNorm(nn.Module):
    """LayerNorm over the last dim with a separate affine per ensemble member: (E, B, H) -> (E, B, H)."""

    def __init__(self, num: int, dim: int):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(num, 1, dim))
        self.bias = nn.Parameter(torch.zeros(num, 1, dim))
        self.dim = dim

    def forward(self, x: Tensor) -> Tensor:
        return nn.functional.layer_norm(x, (self.dim,)) * self.weight + self.bias


class CriticEnsemble(nn.Module):
    """`num_q` Q networks Q_i(s, a), evaluated together."""

    def __init__(self, obs_dim: int, action_dim: int, hidden_dims: tuple[int, ...], num_q: int,
                 layer_norm: bool):
        super().__init__()
        self.num_q = num_q
        layers: list[nn.Module] = []
        in_dim = obs_dim + action_dim
        for h in hidden_dims:
            layers.append(EnsembleLinear(num_q, in_dim, h))
            if layer_norm:
                layers.append(EnsembleLayerNorm(num_q, h))
            layers.append(nn.ReLU())
            in_dim = h
        layers.append(EnsembleLinear(num_q, in_dim, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, obs: Tensor, action: Tensor) -> Tensor:
        """obs (B, D), action (B, A) -> Q values (num_q, B)."""
        x = torch.cat([obs, action], dim=-1)  # (B, D + A)
        x = x.unsqueeze(0).expand(self.num_q, -1, -1)  # (num_q, B, D + A)
        return self.net(x).squeeze(-1)  # (num_q, B, 1) -> (num_q, B)


class TanhGaussianActor(nn.Module):
    """pi(a|s) = scale * tanh(u) + bias with u ~ N(mu(s), sigma(s)^2)."""

    def __init__(self, obs_dim: int, action_dim: int, hidden_dims: tuple[int, ...], log_std_min: float,
                 log_std_max: float, action_low: np.ndarray, action_high: np.ndarray):
        super().__init__()
        self.net = _mlp(obs_dim, hidden_dims, 2 * action_dim)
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
            out.update(actor_loss=float(actor_loss.detach()), alpha=float(alpha), entropy=float(-logp.mean().detach()))

        if self.num_updates % cfg.target_update_every == 0:
            with torch.no_grad():
                for p_t, p in zip(self.critic_target.parameters(), self.critic.parameters(), strict=True):
                    p_t.lerp_(p, cfg.tau)  # EMA: p_t <- p_t + tau * (p - p_t)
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


# ----------------------------------------------------------------------------------------------------------
# Replay buffer
# ----------------------------------------------------------------------------------------------------------


class ReplayBuffer:
    """Circular buffer of transitions (obs, action, reward, next_obs, stop_bootstrap) as torch tensors."""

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


# ----------------------------------------------------------------------------------------------------------
# Environments
# ----------------------------------------------------------------------------------------------------------


def _check_env_id(env_id: str) -> None:
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401  (registers the ManiSkill tasks)

    if env_id not in gym.registry:
        raise ValueError(
            f"unknown ManiSkill env id {env_id!r}; pass a registered id such as 'PickCube-v1' "
            "(see mani_skill.utils.registration.REGISTERED_ENVS)"
        )


def make_maniskill_env(env_id: str, control_mode: str, reward_mode: str, sim_backend: str, num_envs: int):
    """One ManiSkill env in privileged state mode (num_envs must be 1 for the CPU backend)."""
    import gymnasium as gym

    _check_env_id(env_id)
    backend = "physx_cpu" if sim_backend == "cpu" else "physx_cuda"
    try:
        return gym.make(env_id, num_envs=num_envs, obs_mode="state", control_mode=control_mode,
                        reward_mode=reward_mode, sim_backend=backend, render_mode=None)
    except (AssertionError, KeyError, ValueError) as e:  # ManiSkill asserts on unknown controllers
        raise ValueError(f"cannot make {env_id} with control_mode={control_mode!r}, "
                         f"reward_mode={reward_mode!r}: {e}") from e


class StateVecEnv:
    """N ManiSkill envs in state mode behind one batched torch interface with time-limit-only episodes.

    Terminations are ignored (ManiSkill's evaluation convention); each env auto-resets after
    `max_episode_steps`. CPU: N separate single-env instances stepped in a loop. GPU: one physx_cuda
    instance with N sub-scenes through `ManiSkillVectorEnv`.
    """

    def __init__(self, env_id: str, control_mode: str, reward_mode: str, sim_backend: str, num_envs: int,
                 seed: int):
        self.num_envs = num_envs
        self.sim_backend = sim_backend
        self._rng = np.random.default_rng(seed)
        if sim_backend == "cpu":
            self.envs = [make_maniskill_env(env_id, control_mode, reward_mode, "cpu", 1) for _ in range(num_envs)]
            base = self.envs[0].unwrapped
        else:
            from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv

            raw = make_maniskill_env(env_id, control_mode, reward_mode, "gpu", num_envs)
            self.vec = ManiSkillVectorEnv(raw, num_envs, ignore_terminations=True, record_metrics=False)
            base = self.vec.base_env
        from mani_skill.utils import gym_utils

        self.max_episode_steps = int(gym_utils.find_max_episode_steps_value(
            self.envs[0] if sim_backend == "cpu" else raw))
        obs_space, act_space = base.single_observation_space, base.single_action_space
        self.obs_dim = int(np.prod(obs_space.shape))
        self.action_dim = int(np.prod(act_space.shape))
        self.action_low = np.asarray(act_space.low, dtype=np.float32).reshape(-1)
        self.action_high = np.asarray(act_space.high, dtype=np.float32).reshape(-1)
        self.elapsed = np.zeros(num_envs, dtype=np.int64)

    def _seed(self) -> int:
        return int(self._rng.integers(0, 2**31 - 1))

    def reset(self, seeds: list[int] | None = None) -> Tensor:
        """Reset all envs (with the given seeds, else fresh seeds from this env's rng) -> obs (N, D)."""
        seeds = seeds if seeds is not None else [self._seed() for _ in range(self.num_envs)]
        self.elapsed[:] = 0
        if self.sim_backend == "cpu":
            return torch.cat([env.reset(seed=s)[0].float().cpu() for env, s in zip(self.envs, seeds, strict=True)])
        return self.vec.reset(seed=seeds)[0].float()

    def step(self, action: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """action (N, A) -> (obs_after_autoreset (N, D), true_next_obs (N, D), reward (N,), success (N,),
        episode_done (N,) bool). `true_next_obs` is the observation the action led to (before any reset)."""
        self.elapsed += 1
        if self.sim_backend == "cpu":
            out = [env.step(action[i:i + 1].cpu()) for i, env in enumerate(self.envs)]
            next_obs = torch.cat([o[0].float().cpu() for o in out])  # N x (1, D) -> (N, D)
            reward = torch.cat([torch.as_tensor(o[1]).float().reshape(1).cpu() for o in out])  # (N,)
            success = torch.cat([torch.as_tensor(o[4]["success"]).reshape(1).cpu() for o in out])  # (N,)
            done = torch.as_tensor(self.elapsed >= self.max_episode_steps)
            obs = next_obs.clone()
            for i in np.flatnonzero(done.numpy()):
                obs[i] = self.envs[i].reset(seed=self._seed())[0].float().cpu()[0]
                self.elapsed[i] = 0
            return obs, next_obs, reward, success.bool(), done
        obs, reward, _, trunc, info = self.vec.step(action)
        done = trunc.bool()
        next_obs = obs.float().clone()
        success = info["success"]
        if "final_observation" in info:
            next_obs[done] = info["final_observation"][done].float()
            success = info["final_info"]["success"]
            self.elapsed[done.cpu().numpy()] = 0
        return obs.float(), next_obs, reward.float(), success.bool(), done

    def close(self) -> None:
        for env in getattr(self, "envs", []):
            env.close()
        if hasattr(self, "vec"):
            self.vec.close()


def evaluate(policy: Callable[[np.ndarray], np.ndarray], env_id: str, control_mode: str, seeds: list[int],
             num_envs: int = 1, sim_backend: str = "cpu", reward_mode: str = "normalized_dense",
             progress: bool = False, envs: StateVecEnv | None = None) -> dict[str, np.ndarray]:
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


# ----------------------------------------------------------------------------------------------------------
# Checkpoints
# ----------------------------------------------------------------------------------------------------------


def _config_to_json(cfg: SACConfig) -> dict[str, Any]:
    d = dataclasses.asdict(cfg)
    d["hidden_dims"] = list(cfg.hidden_dims)
    return d


def _config_from_json(d: dict[str, Any]) -> SACConfig:
    known = {f.name for f in dataclasses.fields(SACConfig)}
    return SACConfig(**{k: v for k, v in d.items() if k in known})


def _atomic_write_dir(final: Path, write: Callable[[Path], None]) -> None:
    """Write a folder through `write(tmp)` then swap it into `final` (the old one survives any failure)."""
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp", dir=final.parent))
    try:
        write(tmp)
        old = final.parent / f".{final.name}.old"
        if old.exists():
            shutil.rmtree(old)
        if final.exists():
            os.replace(final, old)
        os.replace(tmp, final)
        if old.exists():
            shutil.rmtree(old)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def save_checkpoint(path: Path, agent: SACAgent, env_info: dict[str, Any], counters: dict[str, Any],
                    buffer: ReplayBuffer | None, generator: torch.Generator | None) -> None:
    """Write model + training state + json metadata into folder `path` atomically."""

    def write(tmp: Path) -> None:
        model = {f"agent.{k}": v.detach().cpu().contiguous() for k, v in agent.state_dict().items()}
        save_file(model, str(tmp / MODEL_FILE))
        train = agent.optimizer_tensors()
        if buffer is not None:
            train.update(buffer.state_tensors())
        if generator is not None:
            train["generator_state"] = generator.get_state().cpu()
        save_file(train, str(tmp / TRAIN_STATE_FILE))
        meta = {"format": CHECKPOINT_FORMAT, "config": _config_to_json(agent.cfg), "env": env_info,
                "counters": {**counters, "num_updates": agent.num_updates}}
        (tmp / META_FILE).write_text(json.dumps(meta, indent=2))

    _atomic_write_dir(path, write)


def read_checkpoint_meta(path: str | Path) -> tuple[Path, dict[str, Any]]:
    """Resolve a checkpoint folder (or a run folder holding `checkpoints/last`) and read its json."""
    p = Path(path)
    if (p / "checkpoints" / "last" / META_FILE).is_file():
        p = p / "checkpoints" / "last"
    if not p.exists():
        raise FileNotFoundError(f"SAC checkpoint {str(path)!r} does not exist; pass the folder written by "
                                "train_sac_expert.py (its output_dir or output_dir/checkpoints/<step>)")
    for name in (META_FILE, MODEL_FILE):
        if not (p / name).is_file():
            raise FileNotFoundError(f"SAC checkpoint {str(p)!r} has no {name}; pass a folder written by "
                                    "train_sac_expert.py")
    meta = json.loads((p / META_FILE).read_text())
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{str(p / META_FILE)!r} has format {meta.get('format')!r}, expected "
                         f"{CHECKPOINT_FORMAT!r}; it was not written by this SAC implementation")
    return p, meta


def _build_agent(cfg: SACConfig, env_info: dict[str, Any], device: torch.device) -> SACAgent:
    return SACAgent(cfg, env_info["obs_dim"], env_info["action_dim"], np.asarray(env_info["action_low"]),
                    np.asarray(env_info["action_high"])).to(device)


def _load_model_weights(agent: SACAgent, ckpt_dir: Path) -> None:
    tensors = load_file(str(ckpt_dir / MODEL_FILE))
    state = {k.removeprefix("agent."): v for k, v in tensors.items()}
    agent.load_state_dict(state, strict=True)


# ----------------------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------------------


def _log(path: Path, record: dict[str, Any]) -> None:
    with path.open("a") as f:
        f.write(json.dumps(record) + "\n")


def train(cfg: SACConfig) -> dict[str, Any]:
    """Train SAC per `cfg`; returns the final counters and last evaluation. Writes into cfg.output_dir:
    `checkpoints/last` (and `checkpoints/<step>` at each evaluation) and `metrics.jsonl`."""
    out_dir = Path(cfg.output_dir)
    last_dir = out_dir / "checkpoints" / "last"
    if cfg.resume:
        if not (last_dir / META_FILE).is_file():
            raise FileNotFoundError(f"--resume given but {str(last_dir)!r} holds no checkpoint; drop --resume "
                                    "or point --output_dir at an earlier run")
        ckpt_dir, meta = read_checkpoint_meta(last_dir)
        saved = _config_from_json(meta["config"])
        mismatched = [f"{k}: checkpoint {getattr(saved, k)!r} vs requested {getattr(cfg, k)!r}"
                      for k in IDENTITY_FIELDS if getattr(saved, k) != getattr(cfg, k)]
        if mismatched:
            raise ValueError("cannot resume with a different env/network (" + "; ".join(mismatched)
                             + "); use the checkpoint's settings or a new --output_dir")
    elif out_dir.exists() and (last_dir / META_FILE).is_file():
        raise FileExistsError(f"{str(out_dir)!r} already holds a SAC run; pass --resume=true to continue it "
                              "or choose another --output_dir")

    torch.set_num_threads(cfg.torch_threads)
    device = cfg.resolved_device()
    gen = torch.Generator(device=device)
    gen.manual_seed(cfg.seed)

    counters = {"env_steps": 0, "episodes": 0, "train_seconds": 0.0}
    start_step = 0
    env_seed = cfg.seed
    if cfg.resume:
        start_step = int(meta["counters"]["env_steps"])
        env_seed = cfg.seed + start_step  # fresh env seeds, not a replay of the first episodes
    envs = StateVecEnv(cfg.env_id, cfg.control_mode, cfg.reward_mode, cfg.sim_backend, cfg.num_envs, env_seed)
    eval_envs = StateVecEnv(cfg.env_id, cfg.control_mode, cfg.reward_mode, cfg.sim_backend,
                            min(cfg.num_envs, cfg.eval_episodes), cfg.seed + 1)
    env_info = {"env_id": cfg.env_id, "control_mode": cfg.control_mode, "obs_mode": "state",
                "reward_mode": cfg.reward_mode, "obs_dim": envs.obs_dim, "action_dim": envs.action_dim,
                "action_low": envs.action_low.tolist(), "action_high": envs.action_high.tolist(),
                "max_episode_steps": envs.max_episode_steps}
    agent = _build_agent(cfg, env_info, device)
    buffer = ReplayBuffer(cfg.buffer_size, envs.obs_dim, envs.action_dim, device)
    if cfg.resume:
        if meta["env"]["obs_dim"] != envs.obs_dim or meta["env"]["action_dim"] != envs.action_dim:
            raise ValueError(f"checkpoint dims (obs {meta['env']['obs_dim']}, action {meta['env']['action_dim']})"
                             f" differ from the env's ({envs.obs_dim}, {envs.action_dim})")
        _load_model_weights(agent, ckpt_dir)
        counters.update({k: meta["counters"][k] for k in counters})
        agent.num_updates = int(meta["counters"]["num_updates"])
        if (ckpt_dir / TRAIN_STATE_FILE).is_file():
            ts = load_file(str(ckpt_dir / TRAIN_STATE_FILE))
            agent.load_optimizer_tensors({k: v for k, v in ts.items() if k.endswith(
                ("exp_avg", "exp_avg_sq", "step")) and "_opt." in k})
            if "replay.obs" in ts:
                buffer.load_state_tensors(ts)
            if "generator_state" in ts and device.type == "cpu":
                gen.set_state(ts["generator_state"])
    out_dir.mkdir(parents=True, exist_ok=True)
    metrics_path = out_dir / "metrics.jsonl"
    _atomic_write_dir(out_dir / "config", lambda tmp: (tmp / "sac_config.json").write_text(
        json.dumps(_config_to_json(cfg), indent=2)))

    eval_seeds = list(range(cfg.eval_seed, cfg.eval_seed + cfg.eval_episodes))
    last_eval: dict[str, Any] = {}

    def run_eval(step: int) -> dict[str, Any]:
        def policy(o: np.ndarray) -> np.ndarray:
            return agent.act(torch.as_tensor(o, device=device), deterministic=True).cpu().numpy()

        t0 = time.perf_counter()
        res = evaluate(policy, cfg.env_id, cfg.control_mode, eval_seeds, envs=eval_envs)
        rec = {"type": "eval", "env_steps": step, "episodes": len(eval_seeds),
               "success_once": float(res["success_once"].mean()),
               "success_at_end": float(res["success_at_end"].mean()),
               "return": float(res["return"].mean()), "eval_seconds": time.perf_counter() - t0,
               "train_seconds": counters["train_seconds"],
               "process_cpu_seconds": time.process_time()}  # CPU time of this invocation (shared machines)
        _log(metrics_path, rec)
        return rec

    def checkpoint(step: int, keep_copy: bool) -> None:
        counters["env_steps"] = step
        save_checkpoint(last_dir, agent, env_info, counters, buffer if cfg.save_replay_buffer else None, gen)
        if keep_copy:  # a light, model-only copy per evaluation step (no replay buffer)
            save_checkpoint(out_dir / "checkpoints" / f"{step:09d}", agent, env_info, counters, None, None)

    obs = envs.reset()
    step = start_step
    update_credit = 0.0
    ep_return = torch.zeros(cfg.num_envs)
    ep_success = torch.zeros(cfg.num_envs, dtype=torch.bool)
    recent: list[tuple[float, bool]] = []
    bar = tqdm(total=cfg.total_steps, initial=step, desc="sac", disable=not cfg.progress, mininterval=2.0)
    t_last = t_start = time.perf_counter()
    next_eval = (step // cfg.eval_every + 1) * cfg.eval_every if cfg.eval_every else None
    next_ckpt = (step // cfg.checkpoint_every + 1) * cfg.checkpoint_every if cfg.checkpoint_every else None
    info: dict[str, float] = {}
    try:
        while step < cfg.total_steps:
            if cfg.time_limit_s and time.perf_counter() - t_start > cfg.time_limit_s:
                bar.write(f"[sac] time limit {cfg.time_limit_s:.0f}s reached at step {step}")
                break
            if step < cfg.learning_starts:
                u = torch.rand((cfg.num_envs, envs.action_dim), generator=gen, device=device)
                low = torch.as_tensor(envs.action_low, device=device)
                high = torch.as_tensor(envs.action_high, device=device)
                action = low + u * (high - low)  # uniform over the action box, (N, A)
            else:
                action = agent.act(obs.to(device), deterministic=False, generator=gen)
            agent.obs_rms.update(obs.to(device))
            obs_next, true_next, reward, success, done = envs.step(action)
            # Time-limit ends are not terminal: always bootstrap (ManiSkill baseline's "always" mode).
            buffer.add(obs=obs, next_obs=true_next, action=action, reward=reward,
                       stop_bootstrap=torch.zeros_like(reward))
            ep_return += reward.cpu()
            ep_success |= success.cpu()
            for i in np.flatnonzero(done.cpu().numpy()):
                recent = (recent + [(float(ep_return[i]), bool(ep_success[i]))])[-20:]
                counters["episodes"] += 1
                ep_return[i] = 0.0
                ep_success[i] = False
            obs = obs_next
            step += cfg.num_envs
            bar.update(cfg.num_envs)

            if step >= cfg.learning_starts and buffer.size >= cfg.batch_size:
                update_credit += cfg.utd * cfg.num_envs
                while update_credit >= 1.0:
                    info = agent.update(buffer.sample(cfg.batch_size, gen), gen)
                    update_credit -= 1.0

            now = time.perf_counter()
            counters["train_seconds"] += now - t_last
            t_last = now
            if recent and step % (10 * cfg.num_envs) == 0:
                bar.set_postfix(train_succ=f"{np.mean([s for _, s in recent]):.2f}",
                                ret=f"{np.mean([r for r, _ in recent]):.1f}",
                                alpha=f"{info.get('alpha', float('nan')):.3f}",
                                eval_succ=f"{last_eval.get('success_once', float('nan')):.2f}", refresh=False)
            is_eval = next_eval is not None and step >= next_eval
            if is_eval:
                last_eval = run_eval(step)
                bar.write(f"[sac] step {step}: eval success_once {last_eval['success_once']:.2f} "
                          f"success_at_end {last_eval['success_at_end']:.2f} return {last_eval['return']:.1f} "
                          f"(train {counters['train_seconds']:.0f}s)")
                next_eval += cfg.eval_every
            if is_eval or (next_ckpt is not None and step >= next_ckpt):
                _log(metrics_path, {"type": "train", "env_steps": step, "episodes": counters["episodes"],
                                    "train_success_once": float(np.mean([s for _, s in recent])) if recent
                                    else None, **info})
                checkpoint(step, keep_copy=is_eval)
                while next_ckpt is not None and step >= next_ckpt:
                    next_ckpt += cfg.checkpoint_every
                t_last = time.perf_counter()  # evaluation and saving are not training time
        if not last_eval or last_eval["env_steps"] != step:
            last_eval = run_eval(step)
            bar.write(f"[sac] final step {step}: eval success_once {last_eval['success_once']:.2f} "
                      f"success_at_end {last_eval['success_at_end']:.2f}")
        checkpoint(step, keep_copy=True)
    finally:
        bar.close()
        envs.close()
        eval_envs.close()
    return {"env_steps": step, "episodes": counters["episodes"], "num_updates": agent.num_updates,
            "last_eval": last_eval}


# ----------------------------------------------------------------------------------------------------------
# Expert interface
# ----------------------------------------------------------------------------------------------------------


class SACExpert:
    """A trained SAC actor as a privileged-state expert: deterministic mean action tanh(mu(s))."""

    def __init__(self, agent: SACAgent, env_info: dict[str, Any], counters: dict[str, Any]):
        self.agent = agent.eval()
        self.env_info = env_info
        self.counters = counters
        self.device = next(agent.parameters()).device

    @classmethod
    def load(cls, path: str | Path, device: str | torch.device = "cpu") -> SACExpert:
        """Load from a checkpoint folder or a run folder (uses its `checkpoints/last`)."""
        ckpt_dir, meta = read_checkpoint_meta(path)
        cfg = _config_from_json(meta["config"])
        agent = _build_agent(cfg, meta["env"], torch.device(device))
        _load_model_weights(agent, ckpt_dir)
        return cls(agent, meta["env"], meta["counters"])

    @property
    def env_id(self) -> str:
        return self.env_info["env_id"]

    @property
    def control_mode(self) -> str:
        return self.env_info["control_mode"]

    @property
    def obs_dim(self) -> int:
        return int(self.env_info["obs_dim"])

    @property
    def action_dim(self) -> int:
        return int(self.env_info["action_dim"])

    def check_env(self, env_id: str, control_mode: str) -> None:
        """Raise ValueError unless this expert was trained on `env_id` with `control_mode`."""
        if (env_id, control_mode) != (self.env_id, self.control_mode):
            raise ValueError(f"SAC expert was trained on {self.env_id} with control_mode={self.control_mode}, "
                             f"not {env_id} with control_mode={control_mode}; use a matching env or checkpoint")

    def reset(self, env_ids: np.ndarray | list[int] | None = None) -> None:
        """No per-episode state (the policy is Markov in the privileged state); `env_ids` is accepted for
        interface parity with the scripted expert."""

    def act(self, environment_state: np.ndarray) -> np.ndarray:
        """environment_state (N, D_priv) ManiSkill flat state -> actions (N, A) float32 within bounds."""
        x = np.asarray(environment_state, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.obs_dim:
            raise ValueError(f"environment_state must have shape (N, {self.obs_dim}) for {self.env_id}, "
                             f"got {x.shape}; pass ManiSkill's flat obs_mode='state' vector")
        with torch.no_grad():
            a = self.agent.act(torch.from_numpy(x).to(self.device), deterministic=True)
        return a.cpu().numpy().astype(np.float32)
