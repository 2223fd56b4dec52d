"""SAC training configuration and its json form (as stored in checkpoints)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from operator import attrgetter
from typing import Any

import torch

from lerobot_flowmpc.cli_config import EpisodeEvalConfig

# Config fields (dotted: nested) that must agree between a checkpoint and a resumed run (they fix the env or
# the network).
IDENTITY_FIELDS = (
    "env.task", "env.control_mode", "env.reward_mode", "hidden_dims", "num_q", "critic_layer_norm",
    "obs_norm",
)
# Flat keys of checkpoints written before the env settings were nested -> their `SACEnvConfig` field.
_FLAT_ENV_KEYS = {"env_id": "task", "control_mode": "control_mode", "reward_mode": "reward_mode",
                  "sim_backend": "sim_backend"}
# Keys of checkpoints written before the options took the names of the other CLIs -> their field now.
_RENAMED_KEYS = {"eval_every": "eval_freq", "checkpoint_every": "save_freq", "num_envs": "n_envs",
                 "utd": "utd_ratio"}
_FLAT_EVAL_KEYS = {"eval_episodes": "n_episodes", "eval_seed": "seed"}


@dataclass
class SACEvalConfig(EpisodeEvalConfig):
    """SAC's evaluations: deterministic actions on fixed seeds."""

    # Episodes per evaluation (seeds seed, seed + 1, ...).
    n_episodes: int = 20
    # Parallel envs for evaluation.
    batch_size: int = 2
    # First seed of the evaluation episodes (kept away from the training seeds).
    seed: int = 1_000_000


@dataclass
class SACEnvConfig:
    """The ManiSkill env SAC trains in, always in obs_mode="state" (names as `--env.*` of `lerobot-eval`)."""

    # ManiSkill task id (registered by `mani_skill.envs`).
    task: str = "PickCube-v1"
    # ManiSkill controller; the team default is the 4-D end-effector delta position controller.
    control_mode: str = "pd_ee_delta_pos"
    # ManiSkill reward mode used for learning (dense shaping; success is still the env's binary flag).
    reward_mode: str = "normalized_dense"
    # Simulation backend: "cpu" (one env per ManiSkill instance, stepped in a loop) or "gpu" (physx_cuda).
    sim_backend: str = "cpu"

    def __post_init__(self) -> None:
        if self.sim_backend not in ("cpu", "gpu"):
            raise ValueError(f"sim_backend must be 'cpu' or 'gpu', got {self.sim_backend!r}")


@dataclass
class SACConfig:
    """Everything a SAC training run needs.

    Defaults follow ManiSkill 3's state-based SAC baseline (examples/baselines/sac: gamma 0.8, tau 0.005,
    learning rates 3e-4, 3x256 MLPs with LayerNorm critics, log-std in [-5, 2], target update every 2
    gradient steps, always bootstrap at time limits) except the batch (256 instead of 4096, sized for a CPU)
    and the initial temperature (0.2 instead of 1.0, so short CPU runs are not spent shrinking alpha).
    """

    # The env trained in (`--env.task`, `--env.control_mode`, `--env.reward_mode`, `--env.sim_backend`).
    env: SACEnvConfig = field(default_factory=SACEnvConfig)
    # Number of parallel training envs.
    n_envs: int = 1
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
    utd_ratio: float = 0.5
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
    eval_freq: int = 10_000
    # Evaluation episodes: --eval.n_episodes, --eval.batch_size, --eval.seed.
    eval: SACEvalConfig = field(default_factory=SACEvalConfig)
    # Save a checkpoint every this many env steps (0: only at evaluations and the end).
    save_freq: int = 10_000
    # Store the replay buffer in the checkpoint so that --resume continues exactly.
    save_replay_buffer: bool = True
    # Show a tqdm progress bar.
    progress: bool = True

    def __post_init__(self) -> None:
        self.hidden_dims = tuple(int(h) for h in self.hidden_dims)
        positive = {
            "n_envs": self.n_envs, "total_steps": self.total_steps, "buffer_size": self.buffer_size,
            "batch_size": self.batch_size, "target_update_every": self.target_update_every,
            "actor_update_every": self.actor_update_every, "num_q": self.num_q,
            "torch_threads": self.torch_threads,
        }
        for name, value in positive.items():
            if value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        for name in ("learning_starts", "eval_freq", "save_freq", "time_limit_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        if self.utd_ratio <= 0:
            raise ValueError(f"utd_ratio must be > 0, got {self.utd_ratio}")
        if self.init_alpha <= 0:
            raise ValueError(f"init_alpha must be > 0, got {self.init_alpha}")
        if not self.hidden_dims or min(self.hidden_dims) < 1:
            raise ValueError(f"hidden_dims must be non-empty positive widths, got {self.hidden_dims}")
        if self.log_std_min >= self.log_std_max:
            raise ValueError(f"log_std_min ({self.log_std_min}) must be < log_std_max ({self.log_std_max})")
        if self.env.sim_backend == "cpu" and self.device == "cuda" and not torch.cuda.is_available():
            raise ValueError("device='cuda' but CUDA is not available; use --device=cpu")

    def resolved_device(self) -> torch.device:
        """The torch device networks live on."""
        if self.device == "auto":
            return torch.device("cuda" if torch.cuda.is_available() else "cpu")
        return torch.device(self.device)


def config_field(cfg: SACConfig, name: str) -> Any:
    """The value of a field of `cfg` by its (dotted) name, e.g. "env.task"."""
    return attrgetter(name)(cfg)


def config_to_json(cfg: SACConfig) -> dict[str, Any]:
    """The config as a json-serialisable dict (the env nested, tuples become lists)."""
    d = dataclasses.asdict(cfg)
    d["hidden_dims"] = list(cfg.hidden_dims)
    return d


def config_from_json(d: dict[str, Any]) -> SACConfig:
    """Inverse of `config_to_json`, also for checkpoints with flat env or evaluation keys (env_id,
    eval_episodes, ...) or earlier names (eval_every, checkpoint_every); keys that are not (or no longer)
    config fields are dropped."""
    d = {_RENAMED_KEYS.get(k, k): v for k, v in d.items()}
    nested = {}
    for name, flat_keys, cls in (("env", _FLAT_ENV_KEYS, SACEnvConfig),
                                 ("eval", _FLAT_EVAL_KEYS, SACEvalConfig)):
        values = dict(d.pop(name, None) or {})
        for flat, field_name in flat_keys.items():
            if flat in d:
                values.setdefault(field_name, d.pop(flat))
        known = {f.name for f in dataclasses.fields(cls)}
        nested[name] = cls(**{k: v for k, v in values.items() if k in known})
    known = {f.name for f in dataclasses.fields(SACConfig)} - set(nested)
    return SACConfig(**nested, **{k: v for k, v in d.items() if k in known})
