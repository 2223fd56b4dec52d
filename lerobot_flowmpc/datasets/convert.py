"""ManiSkill trajectory files (`.h5` + `.json` from `RecordEpisode`, `replay_trajectory`, RL or
motion-planning demos) -> LeRobotDataset v3, written through LeRobot's own API (`create` / `add_frame` /
`save_episode` / `finalize`), in the layout `collect.py` writes.

Alignment: a ManiSkill trajectory of T transitions has T+1 observations and T actions / rewards / flags.
LeRobot frame t (t = 0..T-1) holds observation t, action t and the outcome of that action:
`next.reward` = reward t, `next.done` = terminated t | truncated t, `next.success` = success t. The last
observation (after the final action) has no action and is dropped, as LeRobot datasets do.

Observations are mapped by the env's own `map_observation` (so cameras and `observation.state` are exactly
what the `maniskill` env returns): the file's obs is first put into the env's internal form, a flat
privileged state vector (+ `sensor_data` for cameras). Supported file obs modes: "state" (flat vector),
"rgb+state" (flat `obs/state` + cameras), and "rgb" / "rgb+state_dict" / "state_dict" (`obs/agent` +
`obs/extra` [+ cameras]; entries of the privileged vector that the file lacks, e.g. the object pose of a plain
"rgb" file, make `--env.privileged_state=true` and `--env.obs_mode=state` fail with a clear error).

Rewards: with reward_mode "sparse" (binary, the paper's) the file's rewards are used when it was recorded
with reward_mode="sparse", otherwise they are derived from its success (and fail) flags exactly like
ManiSkill's sparse reward (success - fail). Other reward modes need a file recorded in that mode.

Episodes are streamed one at a time (h5py reads one trajectory's arrays with one slice per array; the next
episode is read while LeRobot encodes the current one, so at most two are in memory: flat in the number of
episodes). Everything is written into a temporary sibling folder that is renamed at the end, so a failed
conversion leaves nothing behind.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import h5py
from tqdm import tqdm

from lerobot_flowmpc.datasets.env_metadata import env_metadata, write_env_metadata
from lerobot_flowmpc.datasets.features import DONE, REWARD, SUCCESS, lerobot_frame
from lerobot_flowmpc.datasets.trajectory_file import (
    ConversionError,
    Trajectory,
    env_config_from_trajectory,
    file_obs_mode,
    load_trajectory_json,
)
from lerobot_flowmpc.datasets.writer_options import WriterOptions
from lerobot_flowmpc.datasets.writing import (
    abandon_dataset,
    atomic_output_dir,
    check_new_dataset_root,
    create_dataset,
)
from lerobot_flowmpc.envs.configuration_maniskill import ManiSkillEnvConfig
from lerobot_flowmpc.envs.maniskill import map_observation

logger = logging.getLogger(__name__)


@dataclasses.dataclass
class ConvertResult:
    """What a conversion wrote."""

    root: Path
    num_episodes: int
    num_frames: int
    env_cfg: ManiSkillEnvConfig
    seconds: float = 0.0


def _episode_frames(traj: Trajectory, task: str) -> Iterator[dict[str, Any]]:
    cfg = traj.cfg
    mapped = map_observation(traj.ms_observation(), cfg)  # batched over the T observations kept
    cols = traj.columns()
    T = cols["action"].shape[0]
    for t in range(T):
        env_state = mapped["environment_state"][t] if cfg.privileged_state else None
        images = {cam: mapped["pixels"][cam][t] for cam in cfg.cameras}  # {cam: (H, W, 3) uint8}
        yield lerobot_frame(task, mapped["agent_pos"][t], images, env_state, cols["action"][t],
                            cols[REWARD][t], cols[DONE][t], cols[SUCCESS][t])


def _no_episode_message(h5_path: Path, n_listed: int) -> str:
    """Why a conversion would write no episode (`n_listed` episodes read, all dropped by only_successful)."""
    if n_listed == 0:
        return (
            f"No episode to convert: {h5_path.with_suffix('.json')} lists none; pass a trajectory recorded "
            "with at least one episode."
        )
    return (
        f"No episode of {h5_path} to convert: none of its {n_listed} episodes is successful at the end "
        "(only_successful=True); drop --only_successful, or record more or better demos."
    )


def convert_maniskill(
    h5_path: str | Path,
    root: str | Path,
    repo_id: str = "local/maniskill_demos",
    obs_mode: str | None = None,
    privileged_state: bool = False,
    reward_mode: str = "sparse",
    camera_size: tuple[int, int] | None = None,
    use_videos: bool = True,
    only_successful: bool = False,
    max_episodes: int | None = None,
    progress: bool = True,
    writer: WriterOptions | None = None,
) -> ConvertResult:
    """Convert one ManiSkill `.h5` (+ `.json`) into a new LeRobotDataset at `root` (must not exist).

    `writer`: codec / quality / thread options of LeRobot's writer (default `WriterOptions()`: h264).

    Raises ConversionError (a ValueError) for bad input and FileExistsError when `root` exists; nothing is
    left at `root` (or beside it) when it fails. Every episode is checked before anything is written: its
    structure, NaN/inf in its actions, rewards and state observations, actions outside the control mode's
    bounds (`ACTION_BOUNDS`), and that at least one episode is left to write.
    """
    t0 = time.perf_counter()
    h5_path, root = Path(h5_path), Path(root)
    if max_episodes is not None and max_episodes < 1:
        raise ConversionError(
            f"max_episodes must be >= 1, got {max_episodes!r}: pass a positive --n_episodes, or leave it "
            "out to convert every episode."
        )
    root = check_new_dataset_root(root)
    if not h5_path.is_file():
        raise ConversionError(f"Trajectory file {h5_path} not found; pass the path of a ManiSkill .h5 file.")
    meta = load_trajectory_json(h5_path)
    cfg = env_config_from_trajectory(meta, obs_mode, privileged_state, reward_mode, camera_size)
    file_reward_mode = (meta["env_info"].get("env_kwargs") or {}).get("reward_mode", "normalized_dense")
    reward_from_file = file_reward_mode == reward_mode
    if not reward_from_file and reward_mode != "sparse":
        raise ConversionError(
            f"reward_mode={reward_mode!r} needs a file recorded with it "
            f"(this one used {file_reward_mode!r}); "
            "use reward_mode='sparse' (derived from success flags) or re-record."
        )
    try:
        f = h5py.File(h5_path, "r")
    except OSError as err:
        raise ConversionError(
            f"Cannot open {h5_path} as HDF5 ({err}); the file is truncated or corrupt."
        ) from err
    with f:
        episodes = meta["episodes"][:max_episodes] if max_episodes is not None else meta["episodes"]
        trajs = []
        try:
            for ep in episodes:
                name = f"traj_{ep['episode_id']}"
                if name not in f:
                    raise ConversionError(
                        f"{h5_path.name} has no {name} although the json lists it; the .h5 is truncated "
                        "(recording interrupted?) or belongs to another json."
                    )
                traj = Trajectory(f[name], name, cfg, reward_from_file)
                T = traj.validate()
                if T != ep.get("elapsed_steps", T):
                    raise ConversionError(
                        f"{name} has {T} steps but the json says {ep['elapsed_steps']}; "
                        "the file is truncated."
                    )
                traj.check_values(h5_path)
                if only_successful and not bool(traj.g["success"][-1]):
                    continue
                trajs.append((traj, T))
        except (OSError, KeyError) as err:
            raise ConversionError(
                f"Reading {h5_path} failed ({err}); the file is truncated or corrupt."
            ) from err
        if not trajs:
            raise ConversionError(_no_episode_message(h5_path, len(episodes)))
        max_len = max(T for _, T in trajs)
        num_frames = 0
        with atomic_output_dir(root) as tmp:
            ds = create_dataset(tmp, repo_id, cfg, use_videos, max_len, writer)
            try:

                def read(traj: Trajectory) -> list[dict[str, Any]]:
                    try:
                        return list(_episode_frames(traj, cfg.task_description))
                    except (OSError, KeyError) as err:
                        raise ConversionError(
                            f"Reading {traj.name} of {h5_path} failed ({err}); "
                            "the file is truncated or corrupt."
                        ) from err

                bar = tqdm(total=len(trajs), desc="convert", unit="ep", disable=not progress)
                frames = read(trajs[0][0])
                for i in range(len(trajs)):
                    for frame in frames:
                        ds.add_frame(frame)
                    num_frames += len(frames)
                    # Read the next episode while the encoder process still works on this one's frames
                    # (two episodes in memory at most).
                    frames = read(trajs[i + 1][0]) if i + 1 < len(trajs) else []
                    ds.save_episode()
                    bar.update(1)
                    bar.set_postfix(frames=num_frames)
                bar.close()
                ds.finalize()
            except BaseException:
                abandon_dataset(ds)
                raise
            write_env_metadata(
                tmp,
                env_metadata(
                    cfg,
                    source="convert",
                    source_file=h5_path.name,
                    source_obs_mode=file_obs_mode(meta),
                    source_reward_mode=file_reward_mode,
                    source_type=meta.get("source_type"),
                ),
            )
    return ConvertResult(root, len(trajs), num_frames, cfg, time.perf_counter() - t0)


__all__ = ["ConversionError", "ConvertResult", "convert_maniskill", "env_config_from_trajectory"]
