"""``flowmpc-collect`` and ``flowmpc-convert``: expert demonstrations as a LeRobotDataset v3.

Options are draccus configs (``CollectConfig``, ``ConvertConfig``) like ``lerobot-train``'s: ``--help``
lists each with its default, ``--config_path=<file>.json`` (or .yaml) reads them from a file, flags beside
it override it. The env is named as in ``lerobot-eval --env.type=maniskill`` (``--env.task``,
``--env.obs_mode``, ...), the output dataset as in ``lerobot-record`` (``--dataset.repo_id``,
``--dataset.root``, ``--dataset.push_to_hub``, ...).

Examples::

    flowmpc-collect --n_episodes=100 --dataset.root=outputs/datasets/pickcube_rgb
    flowmpc-collect --expert=sac --expert_path=outputs/sac/pickcube --env.obs_mode=state \\
        --n_episodes=500 --only_successful=true --dataset.root=outputs/datasets/pickcube_state
    flowmpc-convert --traj_path=demos/PickCube-v1/trajectory.rgb.pd_ee_delta_pos.h5 \\
        --dataset.root=outputs/datasets/converted --dataset.repo_id=local/converted

Logic: ``lerobot_flowmpc.datasets.collect`` and ``lerobot_flowmpc.datasets.convert``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from lerobot_flowmpc.cli_config import parse_cli
from lerobot_flowmpc.datasets.collect import EXPERTS, SUCCESS_CRITERIA, collect_demos, push_dataset
from lerobot_flowmpc.datasets.convert import convert_maniskill
from lerobot_flowmpc.datasets.writer_options import DatasetOutputConfig
from lerobot_flowmpc.datasets.writing import quiet_writer_logs
from lerobot_flowmpc.envs.configuration_maniskill import OBS_MODES, REWARD_MODES, ManiSkillEnvConfig


@dataclass
class CollectConfig:
    """Record expert demonstrations in the `maniskill` env as a LeRobotDataset v3 (flowmpc-collect)."""

    # The env the expert acts in (it always runs on CPU and sees the privileged state).
    env: ManiSkillEnvConfig = field(default_factory=ManiSkillEnvConfig)
    # The dataset written.
    dataset: DatasetOutputConfig = field(default_factory=DatasetOutputConfig)
    # Number of episodes to write.
    n_episodes: int = 10
    # Episode i is reset with seed + i (kept or not), so a collection is reproducible.
    seed: int = 0
    # Who acts: scripted (the scripted pick expert) or sac (the SAC checkpoint at expert_path).
    expert: str = "scripted"
    # SAC checkpoint folder (flowmpc-train-sac's output_dir), with expert=sac.
    expert_path: str | None = None
    # Discard failed episodes and roll out until n_episodes succeeded (at most max_attempts rollouts).
    only_successful: bool = False
    # What counts as success: at_end (at the last step) or once (at any step).
    success_criterion: str = "at_end"
    # Rollout cap; null: 3 x n_episodes with only_successful, else n_episodes.
    max_attempts: int | None = None
    # Std of Gaussian noise on the executed and recorded expert actions (DART-style coverage); 0: clean.
    action_noise_std: float = 0.0

    def validate(self) -> None:
        """Raise ValueError naming the flag of the first bad value."""
        self.dataset.validate()
        if self.n_episodes < 1:
            raise ValueError(f"--n_episodes must be >= 1, got {self.n_episodes}")
        if self.expert not in EXPERTS:
            raise ValueError(f"--expert must be one of {list(EXPERTS)}, got {self.expert!r}")
        if self.success_criterion not in SUCCESS_CRITERIA:
            raise ValueError(
                f"--success_criterion must be one of {list(SUCCESS_CRITERIA)}, got {self.success_criterion!r}"
            )


@dataclass
class ConvertEnvOptions:
    """What the dataset's env observes and is rewarded by (task, controller, cameras: the file's)."""

    # rgb (camera + proprioception) or state (ManiSkill's flat state); null: rgb if the file has cameras.
    obs_mode: str | None = None
    # Also write observation.environment_state (ManiSkill's flat privileged state).
    privileged_state: bool = False
    # sparse: binary, from the file or derived from its success flags; dense / normalized_dense: the file's.
    reward_mode: str = "sparse"


@dataclass
class ConvertConfig:
    """Convert a ManiSkill trajectory (.h5 + .json) into a LeRobotDataset v3 (flowmpc-convert)."""

    # ManiSkill .h5 trajectory file (its .json must sit beside it); required.
    traj_path: str | None = None
    # Observations and reward of the dataset.
    env: ConvertEnvOptions = field(default_factory=ConvertEnvOptions)
    # The dataset written.
    dataset: DatasetOutputConfig = field(default_factory=DatasetOutputConfig)
    # Keep only the episodes successful at their last step.
    only_successful: bool = False
    # Convert only the first n_episodes episodes of the file; null: all of them.
    n_episodes: int | None = None

    def validate(self) -> None:
        """Raise ValueError naming the flag of the first bad value."""
        if not self.traj_path:
            raise ValueError("--traj_path is required: the ManiSkill .h5 trajectory file to convert")
        self.dataset.validate()
        if self.env.obs_mode is not None and self.env.obs_mode not in OBS_MODES:
            raise ValueError(f"--env.obs_mode must be one of {list(OBS_MODES)} or null, "
                             f"got {self.env.obs_mode!r}")
        if self.env.reward_mode not in REWARD_MODES:
            raise ValueError(f"--env.reward_mode must be one of {list(REWARD_MODES)}, "
                             f"got {self.env.reward_mode!r}")
        if self.n_episodes is not None and self.n_episodes < 1:
            raise ValueError(f"--n_episodes must be >= 1 (or null: all), got {self.n_episodes}")


def collect_main(argv: Sequence[str] | None = None) -> int:
    """``flowmpc-collect``: parse `argv` (default: the command line), collect, print a summary line."""
    cfg = parse_cli(CollectConfig, argv)
    try:
        cfg.validate()
        quiet_writer_logs()
        res = collect_demos(
            cfg.env,
            cfg.dataset.root,
            cfg.n_episodes,
            repo_id=cfg.dataset.repo_id,
            expert=cfg.expert,
            expert_path=cfg.expert_path,
            seed=cfg.seed,
            keep_only_successful=cfg.only_successful,
            success_criterion=cfg.success_criterion,
            max_attempts=cfg.max_attempts,
            use_videos=cfg.dataset.video,
            writer=cfg.dataset.writer,
            action_noise_std=cfg.action_noise_std,
        )
    except (ValueError, FileExistsError, RuntimeError) as err:
        raise SystemExit(f"error: {err}") from None
    print(
        f"wrote {res.num_episodes} episodes / {res.num_frames} frames to {res.root} in {res.seconds:.1f} s; "
        f"success rate {res.success_rate:.1%} over {res.attempts} rollouts"
    )
    if cfg.dataset.push_to_hub:
        push_dataset(cfg.dataset.repo_id, res.root, private=cfg.dataset.private)
    return 0


def convert_main(argv: Sequence[str] | None = None) -> int:
    """``flowmpc-convert``: parse `argv` (default: the command line), convert, print a summary line."""
    cfg = parse_cli(ConvertConfig, argv)
    try:
        cfg.validate()
        quiet_writer_logs()
        res = convert_maniskill(
            cfg.traj_path,
            cfg.dataset.root,
            repo_id=cfg.dataset.repo_id,
            obs_mode=cfg.env.obs_mode,
            privileged_state=cfg.env.privileged_state,
            reward_mode=cfg.env.reward_mode,
            use_videos=cfg.dataset.video,
            only_successful=cfg.only_successful,
            max_episodes=cfg.n_episodes,
            writer=cfg.dataset.writer,
        )
    except (ValueError, FileExistsError) as err:
        raise SystemExit(f"error: {err}") from None
    print(
        f"wrote {res.num_episodes} episodes / {res.num_frames} frames to {res.root} "
        f"({res.num_frames / max(res.seconds, 1e-9):.0f} frames/s)"
    )
    if cfg.dataset.push_to_hub:
        push_dataset(cfg.dataset.repo_id, res.root, private=cfg.dataset.private)
    return 0


__all__ = ["CollectConfig", "ConvertConfig", "ConvertEnvOptions", "collect_main", "convert_main"]
