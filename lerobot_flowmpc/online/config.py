"""``OnlineTrainConfig``: the settings of ``flowmpc-train-online``, parsed by LeRobot's parser (draccus)
like ``lerobot-train``'s, and ``check_config_path`` for its ``--config_path`` file."""

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import draccus

from lerobot.configs.default import DatasetConfig, WandBConfig
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.configs import EnvConfig

import lerobot_flowmpc  # noqa: F401  (registers maniskill + policy types)
from lerobot_flowmpc import compat
from lerobot_flowmpc.cli_config import EpisodeEvalConfig
from lerobot_flowmpc.compat import policy_config_from_cli
from lerobot_flowmpc.envs.configuration_maniskill import ManiSkillEnvConfig


@dataclass
class OnlineEvalConfig(EpisodeEvalConfig):
    """The planner's evaluation during online training (exploration off, fixed seeds)."""

    # Also evaluate the FM policy alone (mode fm_only) once on the same seeds: the curve's reference line.
    fm_baseline: bool = True


@dataclass
class OnlineTrainConfig:
    """Online training run (draccus; ``--policy.path`` or ``--policy.type`` like ``lerobot-train``).

    ``--config_path=<file>.json`` reads these fields from JSON (see configs/); flags beside it override it.
    """

    # Expert LeRobotDataset whose transitions preload the replay (Hub id and/or local root).
    dataset: DatasetConfig
    # Environment collected in (must produce the dataset's features).
    env: EnvConfig = field(default_factory=ManiSkillEnvConfig)
    # Policy to train: a FlowMPC checkpoint (--policy.path) or a fresh config (--policy.type=flowmpc ...).
    policy: PreTrainedConfig | None = None
    # Run folder: checkpoints/, online_rollouts/ (default outputs/train_online/<date>_<job_name>).
    output_dir: Path | None = None
    # Name of the run (logs, wandb).
    job_name: str | None = None
    # Continue from output_dir/checkpoints/last (policy, optimizer, counters, replay).
    resume: bool = False
    # Seed of torch/numpy and of the first collection episode (episode i of the run uses seed + i).
    seed: int = 1000
    # Total env transitions to collect (summed over envs); the run stops at the first episode end past it.
    online_steps: int = 1000
    # Parallel envs for collection.
    n_envs: int = 1
    # Gradient updates per collected transition.
    utd_ratio: float = 1.0
    # Gradient updates on the preloaded replay before the first online episode (0: none).
    warmup_updates: int = 0
    # Replay samples per gradient update.
    batch_size: int = 256
    # Share of each batch drawn from the expert frames (rest: online frames); null: uniform over all.
    expert_fraction: float | None = 0.5
    # Follow the policy's LR schedule over this run's updates (false: constant optimizer LR, as TD-MPC2).
    use_lr_schedule: bool = False
    # Let the planner explore during collection (policy.explore, e.g. FlowMPC's sampling noise).
    explore: bool = True
    # Std of extra Gaussian noise added to executed actions (env units, clipped to [-1, 1]); 0 disables.
    action_noise_std: float = 0.0
    # Evaluate every this many collected env steps (0: only at the end, -1: never).
    eval_freq: int = 0
    # Evaluation episodes: --eval.n_episodes, --eval.batch_size, --eval.seed, --eval.fm_baseline.
    eval: OnlineEvalConfig = field(default_factory=OnlineEvalConfig)
    # Save a checkpoint every this many collected env steps (a final one is always saved).
    save_freq: int = 500
    # Also write the online episodes as a LeRobotDataset in output_dir/online_rollouts at the end.
    save_rollouts: bool = False
    # Weights & Biases logging (LeRobot's WandBLogger).
    wandb: WandBConfig = field(default_factory=WandBConfig)

    @compat.reports_errors
    def __post_init__(self) -> None:
        # "policy": {"path": ..., <field>: ...} in a --config_path file, then --policy.<field> flags.
        from_cli = policy_config_from_cli("policy")
        if from_cli is not None:
            self.policy = from_cli
        for name in ("online_steps", "n_envs", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.utd_ratio < 0:
            raise ValueError(f"utd_ratio must be >= 0, got {self.utd_ratio}")
        if self.expert_fraction is not None and not 0.0 <= self.expert_fraction <= 1.0:
            raise ValueError(f"expert_fraction must be in [0, 1] or null, got {self.expert_fraction}")
        if self.save_freq < 1:
            raise ValueError(f"save_freq must be >= 1, got {self.save_freq}")
        overlap = self.seed_overlap()
        if overlap:
            raise ValueError(overlap)
        if not self.job_name:
            self.job_name = f"online_{self.policy.type if self.policy else 'policy'}"
        if self.output_dir is None:
            stamp = time.strftime(f"%Y-%m-%d/%H-%M-%S_{self.job_name}")
            self.output_dir = Path("outputs/train_online") / stamp

    def collection_seeds(self) -> tuple[int, int]:
        """First and last env seed collection can use (``seed + i`` for episode i; an upper bound)."""
        episode_length = max(1, int(getattr(self.env, "episode_length", 1)))
        batches = math.ceil(math.ceil(self.online_steps / episode_length) / self.n_envs)
        return self.seed, self.seed + batches * self.n_envs - 1

    def seed_overlap(self) -> str | None:
        """Why the evaluation seeds overlap the collection seeds (None when disjoint or no evaluation)."""
        if self.eval_freq < 0:
            return None
        (c0, c1), (e0, e1) = (self.collection_seeds(),
                              (self.eval.seed, self.eval.seed + self.eval.n_episodes - 1))
        if c0 > e1 or e0 > c1:
            return None
        return (f"evaluation seeds {e0}-{e1} overlap the collection seeds {c0}-{c1}, so the run would be "
                f"evaluated on its own training episodes: pass --eval.seed={c1 + 1} or more (or a --seed "
                f"above {e1})")

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        return ["policy"]

    # Attributes LeRobot's WandBLogger reads from a TrainPipelineConfig.
    @property
    def is_reward_model_training(self) -> bool:
        return False

    def to_dict(self) -> dict:
        return draccus.encode(self)


def check_config_path(config_path: str | None) -> None:
    """One-line error for a ``--config_path`` that is missing or not valid JSON (before LeRobot parses it)."""
    if not config_path or not config_path.endswith(".json"):
        return
    try:
        json.loads(Path(config_path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SystemExit(
            f"cannot read --config_path={config_path} ({e}): pass a JSON file such as "
            "configs/online_pickcube_cpu.json"
        ) from e
