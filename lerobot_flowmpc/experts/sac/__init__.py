"""Soft Actor-Critic expert on ManiSkill's privileged flat state (the paper's demonstration expert).

SAC (Haarnoja et al., 2018, arXiv:1812.05905): tanh-squashed Gaussian actor, an ensemble of Q critics with
EMA targets, and automatic entropy tuning. The policy input is exactly ManiSkill's flat ``obs_mode="state"``
vector, so a trained model also acts from ``observation.environment_state`` of the ``maniskill`` env.

One concern per module:
- ``config``: `SACConfig` (every option of ``flowmpc-train-sac``; the env nested as `SACEnvConfig`) and its
  json form; ``cli``: ``flowmpc-train-sac`` (also ``datasets_scripts/train_sac_expert.py``).
- ``networks``: actor, critic ensemble and observation normalizer; ``agent``: `SACAgent`, one SAC update.
- ``buffer``: the replay of transitions; ``env``: `StateVecEnv`, N ManiSkill envs in state mode.
- ``evaluation``: `evaluate_expert`, one deterministic episode per seed; ``checkpoint``: checkpoint folders.
- ``training``: `train`, the resumable training loop; ``expert``: `SACExpert`, a trained actor as expert.
"""

from .agent import SACAgent
from .buffer import TransitionBuffer
from .checkpoint import (
    CHECKPOINT_FORMAT,
    META_FILE,
    MODEL_FILE,
    TRAIN_STATE_FILE,
    read_checkpoint_meta,
    save_checkpoint,
)
from .config import IDENTITY_FIELDS, SACConfig, SACEnvConfig, SACEvalConfig
from .env import StateVecEnv, make_sac_state_env
from .evaluation import evaluate_expert
from .expert import SACExpert
from .networks import CriticEnsemble, RunningMeanStd, TanhGaussianActor
from .training import train

__all__ = [
    "CHECKPOINT_FORMAT",
    "IDENTITY_FIELDS",
    "META_FILE",
    "MODEL_FILE",
    "TRAIN_STATE_FILE",
    "CriticEnsemble",
    "RunningMeanStd",
    "SACAgent",
    "SACConfig",
    "SACEnvConfig",
    "SACEvalConfig",
    "SACExpert",
    "StateVecEnv",
    "TanhGaussianActor",
    "TransitionBuffer",
    "evaluate_expert",
    "make_sac_state_env",
    "read_checkpoint_meta",
    "save_checkpoint",
    "train",
]
