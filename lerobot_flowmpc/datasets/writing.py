"""Writing a new dataset of a ManiSkill env: `create_dataset` (through `fast_writer.FastWriteDataset`,
LeRobot's writer with a cheaper streaming video encoder), `atomic_output_dir` (written into a temporary
sibling folder, renamed at the end: a failed run leaves nothing behind and never touches an existing
folder), `abandon_dataset` (stops a half-written one), and `quiet_writer_logs` for the CLIs."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_flowmpc import compat
from lerobot_flowmpc.atomic import atomic_dir
from lerobot_flowmpc.datasets.fast_writer import FastWriteDataset
from lerobot_flowmpc.datasets.features import lerobot_features
from lerobot_flowmpc.datasets.writer_options import WriterOptions

logger = logging.getLogger(__name__)


def quiet_writer_logs() -> None:
    """For CLIs: hide the per-episode progress bars of `datasets` (LeRobot maps every saved episode) and the
    encoder's informational libav lines, which otherwise flood the terminal."""
    import av
    import datasets

    datasets.disable_progress_bars()
    av.logging.set_level(av.logging.ERROR)
    # LeRobot's video concatenation hands logging back to libav's own callback after each episode, which
    # prints at libav's level (x264's per-file report is INFO): quiet that level too.
    av.logging.set_libav_level(av.logging.ERROR)


# Frames a camera's encoder queue holds before `add_frame` waits (bounds memory on long episodes).
MAX_QUEUED_FRAMES = 256


def create_dataset(
    root: str | Path,
    repo_id: str,
    env_cfg: Any,
    use_videos: bool,
    max_episode_frames: int,
    writer: WriterOptions | None = None,
) -> LeRobotDataset:
    """A new write-mode LeRobotDataset at `root` with the features of `env_cfg`.

    With `writer.streaming`, video frames go to per-camera encoder processes (`EpisodeVideoEncoder`) as they
    are added; their queue holds up to a whole episode (`max_episode_frames`, at most `MAX_QUEUED_FRAMES`),
    so adding an episode in one burst returns while the encoder works, and a full queue waits (no frame is
    ever dropped). Otherwise frames are staged as PNGs by `writer.image_writer_threads` threads and encoded
    (video) or embedded (image mode) at `save_episode`.
    """
    writer = writer or WriterOptions()
    streaming = writer.streaming and use_videos and bool(env_cfg.cameras)
    return FastWriteDataset.create(
        repo_id=repo_id,
        fps=env_cfg.fps,
        features=lerobot_features(env_cfg, use_videos),
        root=root,
        robot_type="panda",
        use_videos=use_videos,
        streaming_encoding=streaming,
        encoder_queue_maxsize=min(max_episode_frames + 1, MAX_QUEUED_FRAMES),
        rgb_encoder=writer.rgb_encoder() if use_videos and env_cfg.cameras else None,
        encoder_threads=writer.encoder_threads,
        image_writer_threads=0 if streaming or not env_cfg.cameras else writer.image_writer_threads,
        # Decoder of this write-mode object, which is never read through; naming one skips LeRobot's probe
        # of the default, which imports torchcodec (about 0.3 s).
        video_backend="pyav",
        video_files_size_in_mb=writer.video_file_mb,
    )


def check_new_dataset_root(root: str | Path) -> Path:
    """`root` as a Path; `FileExistsError` naming --dataset.root when it exists (checked before any work,
    and again by `atomic_output_dir` when the dataset is written)."""
    root = Path(root)
    if root.exists():
        raise FileExistsError(f"Output folder {root} already exists; pick another --dataset.root or "
                              "remove it first.")
    return root


@contextlib.contextmanager
def atomic_output_dir(final: str | Path) -> Iterator[Path]:
    """Yield a not-yet-existing temp path next to `final`; rename it to `final` on success,
    delete it on error.

    Raises `FileExistsError` up front when `final` exists (never overwrites or merges).
    """
    final = check_new_dataset_root(final)
    # LeRobot creates the dataset root itself (it must not exist yet).
    with atomic_dir(final, create=False) as tmp:
        yield tmp


def abandon_dataset(ds: Any) -> None:
    """Stop a half-written dataset's encoders and writers (its folder is deleted afterwards)."""
    try:
        compat.cancel_pending_videos(ds)
        ds.finalize()
    except Exception:  # noqa: BLE001 - best effort: the folder is being discarded
        logger.debug("cleanup of an abandoned dataset failed", exc_info=True)


__all__ = [
    "MAX_QUEUED_FRAMES",
    "abandon_dataset",
    "atomic_output_dir",
    "create_dataset",
    "quiet_writer_logs",
]
