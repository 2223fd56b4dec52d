"""Roll out a privileged expert in the `maniskill` env and record a LeRobotDataset v3 through LeRobot's API.

Frame t of an episode holds the observation the env returned before step t, the expert's action t and that
action's outcome: `next.reward` (the env's reward, binary with reward_mode="sparse"), `next.done`
(terminated | truncated) and `next.success` (ManiSkill's success flag after the action). The observation
after the last action is not stored. Episode i is reset with seed `seed + i` (kept or not), so a collection
is reproducible. fps = the env's control frequency; the task string is the env's task description.

The expert always sees `environment_state` (the env is built with privileged state for it); the dataset
stores `observation.environment_state` only when the env config asks for it (`privileged_state=True`).
An episode is buffered in memory until it is known to be kept, then written with add_frame/save_episode.
NaN/inf in an observation, an expert action (checked before the env executes it) or a reward stops the
collection, naming the episode's index and seed; nothing is written then.

``action_noise_std`` > 0 executes the expert's action plus Gaussian noise of that std (clipped to the action
bounds; noise injection as in DART) and records the executed action. A deterministic expert otherwise
never shows two actions in one state, so a world model trained on its data cannot learn what actions do.
The noise of episode i is drawn from a generator seeded with the episode's seed.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from tqdm import tqdm

from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_flowmpc.datasets.env_metadata import env_metadata, write_env_metadata
from lerobot_flowmpc.datasets.features import REWARD, lerobot_frame
from lerobot_flowmpc.datasets.writer_options import WriterOptions
from lerobot_flowmpc.datasets.writing import (
    abandon_dataset,
    atomic_output_dir,
    check_new_dataset_root,
    create_dataset,
)
from lerobot_flowmpc.envs.configuration_maniskill import ManiSkillEnvConfig

logger = logging.getLogger(__name__)
EXPERTS = ("scripted", "sac")
SUCCESS_CRITERIA = ("at_end", "once")


class Expert(Protocol):
    """What collection needs from an expert (see the team interface)."""

    def reset(self) -> None: ...

    def act(self, environment_state: np.ndarray) -> np.ndarray: ...  # (N, D_priv) -> (N, A) float32


@dataclasses.dataclass
class CollectResult:
    """What a collection wrote."""

    root: Path
    num_episodes: int
    num_frames: int
    attempts: int
    success_rate: float  # over all attempted episodes, by the chosen success criterion
    seconds: float


class NonFiniteEpisodeError(RuntimeError):
    """A rollout produced NaN/inf in a frame's `key` at `step` (raised before that action is executed)."""

    def __init__(self, key: str, step: int):
        super().__init__(f"non-finite values (NaN/inf) in {key} at step {step}")
        self.key, self.step = key, step


def _check_finite(frame: dict[str, Any], step: int) -> None:
    """Raise NonFiniteEpisodeError on the first float entry of `frame` with NaN/inf."""
    for key, value in frame.items():
        value = np.asarray(value)
        if np.issubdtype(value.dtype, np.floating) and not np.isfinite(value).all():
            raise NonFiniteEpisodeError(key, step)


def make_expert(kind: str, env_cfg: ManiSkillEnvConfig, expert_path: str | Path | None = None) -> Expert:
    """`scripted`: the scripted pick expert; `sac`: the SAC checkpoint at `expert_path` (env-checked)."""
    if kind == "scripted":
        if expert_path is not None:
            raise ValueError("--expert_path is only used with --expert=sac; drop it for the scripted expert.")
        from lerobot_flowmpc.experts.scripted import ScriptedPickExpert

        return ScriptedPickExpert(task=env_cfg.task, control_mode=env_cfg.control_mode)
    if kind == "sac":
        if expert_path is None:
            raise ValueError(
                "--expert=sac needs --expert_path=<SAC checkpoint dir from flowmpc-train-sac>."
            )
        try:
            from lerobot_flowmpc.experts.sac import SACExpert
        except ImportError as err:
            raise ValueError(f"The SAC expert is not available in this install ({err}).") from err
        expert = SACExpert.load(expert_path)
        if hasattr(expert, "check_env"):
            expert.check_env(env_cfg.task, env_cfg.control_mode)
        return expert
    raise ValueError(f"Unknown expert {kind!r}; choose one of {list(EXPERTS)}.")


def _expert_env_cfg(env_cfg: ManiSkillEnvConfig) -> ManiSkillEnvConfig:
    """The env the rollout runs in: `env_cfg` with privileged state on (the expert's input), CPU, no render"""
    return dataclasses.replace(env_cfg, privileged_state=True, render=False, sim_backend="cpu")


def rollout_episode(
    env: Any,
    expert: Expert,
    seed: int,
    store_env_state: bool,
    cameras: tuple[str, ...],
    task: str,
    action_noise_std: float = 0.0,
) -> tuple[list[dict[str, Any]], bool, bool]:
    """One episode -> (frames ready for add_frame, success_at_end, success_once).

    Raises NonFiniteEpisodeError when an observation or the expert's action has NaN/inf (before stepping
    the env with it) or a reward does.
    """
    obs, _ = env.reset(seed=seed)
    expert.reset()
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high
    frames: list[dict[str, Any]] = []
    success = success_once = False
    done = False
    while not done:
        action = np.asarray(expert.act(obs["environment_state"][None]), dtype=np.float32)[0]  # (A,)
        if action_noise_std > 0:
            noise = rng.normal(0.0, action_noise_std, action.shape)
            action = np.clip(action + noise, low, high).astype(np.float32)
        step: dict[str, Any] = {OBS_STATE: obs["agent_pos"], ACTION: action}
        if store_env_state:
            step[OBS_ENV_STATE] = obs["environment_state"]
        _check_finite(step, len(frames))
        next_obs, reward, terminated, truncated, info = env.step(action)
        done = bool(terminated or truncated)
        success = bool(info["is_success"])
        success_once |= success
        env_state = obs["environment_state"].copy() if store_env_state else None
        images = {cam: obs["pixels"][cam].copy() for cam in cameras}  # {cam: (H, W, 3) uint8}
        frame = lerobot_frame(task, obs["agent_pos"].copy(), images, env_state, action, reward, done, success)
        _check_finite({REWARD: frame[REWARD]}, len(frames))
        frames.append(frame)
        obs = next_obs
    return frames, success, success_once


def collect_demos(
    env_cfg: ManiSkillEnvConfig,
    root: str | Path,
    num_episodes: int,
    repo_id: str = "local/maniskill_demos",
    expert: str = "scripted",
    expert_path: str | Path | None = None,
    seed: int = 0,
    keep_only_successful: bool = False,
    success_criterion: str = "at_end",
    max_attempts: int | None = None,
    use_videos: bool = True,
    progress: bool = True,
    writer: WriterOptions | None = None,
    action_noise_std: float = 0.0,
) -> CollectResult:
    """Record `num_episodes` expert episodes of `env_cfg` into a new LeRobotDataset at `root`
    (which must not exist).

    keep_only_successful: discard failed episodes and go on until `num_episodes` are kept (at most
    `max_attempts` rollouts, default 3 * num_episodes); success is judged `at_end` (success_at_end) or
    `once` (success at any step). `writer`: codec / quality / thread options of LeRobot's writer
    (default `WriterOptions()`: h264, streamed). `action_noise_std`: std of Gaussian noise added to the
    executed (and recorded) expert actions, in action units (bounds [-1, 1]); 0 records the clean expert.
    """
    if not 0.0 <= action_noise_std <= 1.0:
        raise ValueError(f"action_noise_std must be in [0, 1] (std in action units), got {action_noise_std}.")
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes!r}: pass --n_episodes=N with N >= 1.")
    if success_criterion not in SUCCESS_CRITERIA:
        raise ValueError(
            f"success_criterion must be one of {list(SUCCESS_CRITERIA)}, got {success_criterion!r}."
        )
    max_attempts = (
        max_attempts
        if max_attempts is not None
        else (3 * num_episodes if keep_only_successful else num_episodes)
    )
    if max_attempts < num_episodes:
        raise ValueError(
            f"max_attempts ({max_attempts}) must be >= num_episodes ({num_episodes}): raise --max_attempts "
            "or lower --n_episodes."
        )
    root = check_new_dataset_root(root)
    from lerobot_flowmpc.envs.maniskill import ManiSkillLeRobotEnv

    policy = make_expert(expert, env_cfg, expert_path)
    t0 = time.perf_counter()
    env = ManiSkillLeRobotEnv(_expert_env_cfg(env_cfg))
    kept = frames_written = attempts = successes = 0
    try:
        with atomic_output_dir(root) as tmp:
            ds = create_dataset(tmp, repo_id, env_cfg, use_videos, env_cfg.episode_length, writer)
            try:
                bar = tqdm(
                    total=num_episodes, desc=f"collect {env_cfg.task}", unit="ep", disable=not progress
                )
                while kept < num_episodes:
                    if attempts >= max_attempts:
                        raise RuntimeError(
                            f"Only {kept}/{num_episodes} successful episodes in {attempts} attempts "
                            f"(success rate {successes / attempts:.0%}); raise --max_attempts or check the "
                            "expert."
                        )
                    try:
                        frames, at_end, once = rollout_episode(
                            env,
                            policy,
                            seed + attempts,
                            env_cfg.privileged_state,
                            env_cfg.cameras,
                            env_cfg.task_description,
                            action_noise_std,
                        )
                    except NonFiniteEpisodeError as err:
                        raise RuntimeError(
                            f"collected episode {attempts} (seed {seed + attempts}) has {err}; nothing was "
                            "written: the expert or the simulation diverged, check the expert "
                            "(--expert_path) and the env settings, or start from another --seed."
                        ) from None
                    attempts += 1
                    ok = at_end if success_criterion == "at_end" else once
                    successes += ok
                    if ok or not keep_only_successful:
                        for frame in frames:
                            ds.add_frame(frame)
                        ds.save_episode()
                        kept += 1
                        frames_written += len(frames)
                        bar.update(1)
                    bar.set_postfix(success=f"{successes / attempts:.0%}", tries=attempts)
                bar.close()
                ds.finalize()
            except BaseException:
                abandon_dataset(ds)
                raise
            write_env_metadata(
                tmp,
                env_metadata(
                    env_cfg,
                    source="collect",
                    expert=expert,
                    seed=seed,
                    keep_only_successful=keep_only_successful,
                    success_criterion=success_criterion,
                    attempts=attempts,
                    action_noise_std=action_noise_std,
                ),
            )
    finally:
        env.close()
    return CollectResult(root, kept, frames_written, attempts, successes / attempts, time.perf_counter() - t0)


def push_dataset(repo_id: str, root: str | Path, private: bool = False) -> None:
    """Upload a finished dataset at `root` (with its env metadata) to the Hub as `repo_id`."""
    ds = LeRobotDataset(repo_id, root=root)
    ds.push_to_hub(private=private)


__all__ = [
    "CollectResult",
    "NonFiniteEpisodeError",
    "collect_demos",
    "make_expert",
    "push_dataset",
    "rollout_episode",
]
