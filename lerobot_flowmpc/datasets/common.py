"""Pieces shared by demo collection and trajectory conversion.

- `lerobot_features`: the LeRobotDataset feature spec of a ManiSkill env configuration.
- Env metadata sidecar `meta/maniskill_env.json` (LeRobot's `info.json` is a typed dataclass that drops
  unknown keys, so the env description lives next to it inside `meta/`, which LeRobot always downloads
  and `push_to_hub` uploads): env id, obs/control/reward mode, camera size, privileged state, fps, source.
- `check_env_matches(dataset_meta, env_cfg)`: raises a clear `ValueError` when an env does not match the
  env a dataset was recorded in (for training / evaluation to call).
- `atomic_output_dir`: write a dataset into a temporary sibling folder and rename it at the end, so a
  failed run leaves nothing behind and never touches an existing folder.
- `WriterOptions` / `create_dataset` / `add_writer_args`: how LeRobot writes camera frames (codec, quality,
  encoder threads, PNG writer threads), shared by collection and conversion and exposed on both CLIs, with
  the other output flags both CLIs share (--image, --push_to_hub, --private). `create_dataset` writes through
  `fast_writer.FastWriteDataset` (LeRobot's writer with a cheaper streaming video encoder).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION, DONE, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE, REWARD, SUCCESS

from lerobot_flowmpc.atomic import atomic_dir
from lerobot_flowmpc.datasets.fast_writer import FastWriteDataset

logger = logging.getLogger(__name__)

ENV_META_FILE = "meta/maniskill_env.json"
# Keys of the sidecar that must agree between a dataset and an env.
MATCH_KEYS: tuple[str, ...] = ("env_id", "obs_mode", "control_mode", "reward_mode", "camera_size")


def env_metadata(env_cfg: Any, source: str, **extra: Any) -> dict[str, Any]:
    """The sidecar dict describing the env of `env_cfg` (a `ManiSkillEnvConfig`)."""
    cams = list(env_cfg.cameras)
    meta = {
        "env_id": env_cfg.task,
        "obs_mode": env_cfg.obs_mode,
        "control_mode": env_cfg.control_mode,
        "reward_mode": env_cfg.reward_mode,
        # [height, width] of every camera; None when the obs mode has no camera.
        "camera_size": [env_cfg.camera_height, env_cfg.camera_width] if cams else None,
        "cameras": cams,
        "privileged_state": bool(env_cfg.privileged_state),
        "fps": int(env_cfg.fps),
        "episode_length": int(env_cfg.episode_length),
        "source": source,
    }
    meta.update(extra)
    return meta


def lerobot_features(env_cfg: Any, use_videos: bool = True) -> dict[str, dict]:
    """LeRobotDataset features for `env_cfg`: cameras, state, optional privileged state, action, next.*."""
    img_dtype = "video" if use_videos else "image"
    features: dict[str, dict] = {}
    for cam in env_cfg.cameras:
        features[f"{OBS_IMAGES}.{cam}"] = {
            "dtype": img_dtype,
            "shape": (env_cfg.camera_height, env_cfg.camera_width, 3),
            "names": ["height", "width", "channels"],
        }
    features[OBS_STATE] = {"dtype": "float32", "shape": (env_cfg.agent_pos_dim,), "names": None}
    if env_cfg.privileged_state:
        features[OBS_ENV_STATE] = {"dtype": "float32", "shape": (env_cfg.state_dim,), "names": None}
    features[ACTION] = {"dtype": "float32", "shape": (env_cfg.action_dim,), "names": None}
    features[REWARD] = {"dtype": "float32", "shape": (1,), "names": None}
    features[DONE] = {"dtype": "bool", "shape": (1,), "names": None}
    features[SUCCESS] = {"dtype": "bool", "shape": (1,), "names": None}
    return features


VCODECS: tuple[str, ...] = ("h264", "libsvtav1", "hevc")
# Speed presets used when none is given: x264 "ultrafast", x265 "veryfast"; SVT-AV1 LeRobot's default (12,
# its fastest). Quality used when none is given: for x264 CRF 26, which gives ultrafast the PSNR of x264's
# default (veryfast-class presets at CRF 23); measured on 128x128 PickCube frames with GOP 2: 31.1 dB both,
# ultrafast 2.3x faster to encode (0.38 vs 0.89 ms a frame) and 2.2x faster to decode, files 13% larger.
# x265's own default CRF; LeRobot's default CRF for SVT-AV1.
DEFAULT_PRESETS: dict[str, str | int] = {"h264": "ultrafast", "hevc": "veryfast", "libsvtav1": 12}
DEFAULT_CRF: dict[str, int] = {"h264": 26, "hevc": 28, "libsvtav1": 30}


@dataclasses.dataclass(frozen=True)
class WriterOptions:
    """How `LeRobotDataset.create` writes camera frames (every field maps to one of its arguments)."""

    vcodec: str = "h264"  # video codec: h264 (fast to encode), libsvtav1 (LeRobot's default, smaller), hevc
    crf: int | None = None  # quality, lower = better and bigger; None: DEFAULT_CRF of the codec
    preset: str | int | None = None  # encoder speed preset; None: DEFAULT_PRESETS of the codec
    gop: int = 2  # keyframe interval in frames (LeRobot's default: cheap random access in training)
    encoder_threads: int | None = 1  # threads per camera encoder (small frames: 1 is fastest); None: codec
    image_writer_threads: int = 4  # threads writing PNG frames (image mode, or video staging); 0: synchronous
    # Video: True streams frames to an encoder process per camera as they are added (`EpisodeVideoEncoder`:
    # exact stats over every frame, no PNG round trip; fastest); False: LeRobot stages PNG frames, encoded at
    # save_episode (stats over sampled frames).
    streaming: bool = True
    # A camera's video file is closed and a new one started once it reaches this size (MB). LeRobot appends
    # each episode by remuxing the whole file (about 22 us a frame), so the cost grows with the square of the
    # episodes per file; LeRobot's default, 200 MB, holds ~1900 episodes of 50 128x128 frames, 0.5 MB about
    # 5 (100 converted episodes: 1-2 CPU-s less than with 2 MB; 1000 episodes make ~220 files per camera).
    video_file_mb: float = 0.5

    def __post_init__(self) -> None:
        if self.vcodec not in VCODECS:
            raise ValueError(f"vcodec={self.vcodec!r} is not supported; pick one of {list(VCODECS)}.")
        if self.gop < 1:
            raise ValueError(f"gop={self.gop} must be >= 1 (frames between keyframes).")
        if self.encoder_threads is not None and self.encoder_threads < 1:
            raise ValueError(f"encoder_threads={self.encoder_threads} must be >= 1 (or None: codec decides).")
        if self.image_writer_threads < 0:
            raise ValueError(f"image_writer_threads={self.image_writer_threads} must be >= 0.")
        if not self.video_file_mb > 0:
            raise ValueError(f"video_file_mb={self.video_file_mb} must be > 0 (MB per video file).")

    def rgb_encoder(self) -> Any:
        """LeRobot's `RGBEncoderConfig` for these options (it checks the codec and options with PyAV)."""
        from lerobot.configs.video import RGBEncoderConfig

        preset = self.preset if self.preset is not None else DEFAULT_PRESETS[self.vcodec]
        crf = self.crf if self.crf is not None else DEFAULT_CRF[self.vcodec]
        return RGBEncoderConfig(vcodec=self.vcodec, crf=crf, preset=preset, g=self.gop)


def add_writer_args(p: argparse.ArgumentParser) -> None:
    """Add the output flags shared by the dataset CLIs: --image, the `WriterOptions` flags (--vcodec, --crf,
    --preset, --gop, --encoder_threads, --no_streaming_encoding, --video_file_mb, --image_writer_threads) and
    --push_to_hub /
    --private (both need --repo_id, which each CLI defines)."""
    d = WriterOptions()
    g = p.add_argument_group("dataset writer (LeRobotDataset.create)")
    g.add_argument("--image", action="store_true", help="store camera frames as PNG images instead of video")
    g.add_argument("--vcodec", choices=VCODECS, default=d.vcodec, help="video codec (default: %(default)s)")
    g.add_argument(
        "--crf", type=int, default=None, help=f"video quality, lower = better (per codec: {DEFAULT_CRF})"
    )
    g.add_argument(
        "--preset",
        default=None,
        help=f"encoder speed preset, x264 name or SVT-AV1 0-13 (default per codec: {DEFAULT_PRESETS})",
    )
    g.add_argument("--gop", type=int, default=d.gop, help="frames between keyframes (default: %(default)s)")
    g.add_argument(
        "--encoder_threads",
        type=int,
        default=d.encoder_threads,
        help="threads per camera encoder; 0 lets the codec decide (default: %(default)s)",
    )
    g.add_argument(
        "--no_streaming_encoding",
        action="store_true",
        help="stage video frames as PNGs and encode at the end of each episode instead of streaming them",
    )
    g.add_argument(
        "--video_file_mb",
        type=float,
        default=d.video_file_mb,
        help="start a new video file per camera once one reaches this many MB (default: %(default)s)",
    )
    g.add_argument(
        "--image_writer_threads",
        type=int,
        default=d.image_writer_threads,
        help="threads writing PNG frames with --image (default: %(default)s)",
    )
    h = p.add_argument_group("Hugging Face Hub")
    h.add_argument("--push_to_hub", action="store_true", help="upload the dataset to the Hub as --repo_id")
    h.add_argument("--private", action="store_true", help="with --push_to_hub: create a private repo")


def writer_options_from_args(args: argparse.Namespace) -> WriterOptions:
    """`WriterOptions` from the flags of `add_writer_args` (raises ValueError naming a bad value)."""
    preset: str | int | None = args.preset
    if isinstance(preset, str) and preset.lstrip("-").isdigit():
        preset = int(preset)  # SVT-AV1 presets are numbers
    return WriterOptions(
        vcodec=args.vcodec,
        crf=args.crf,
        preset=preset,
        gop=args.gop,
        encoder_threads=args.encoder_threads or None,
        image_writer_threads=args.image_writer_threads,
        streaming=not args.no_streaming_encoding,
        video_file_mb=args.video_file_mb,
    )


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


def write_env_metadata(root: str | Path, meta: dict[str, Any]) -> None:
    """Write the sidecar into the dataset at `root`."""
    path = Path(root) / ENV_META_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(meta, indent=2) + "\n")


def read_env_metadata(dataset_meta: Any) -> dict[str, Any]:
    """Sidecar of a dataset given as a dict, a dataset root path, or anything with a `.root` (LeRobotDataset,
    LeRobotDatasetMetadata)."""
    if isinstance(dataset_meta, dict):
        return dataset_meta
    root = Path(getattr(dataset_meta, "root", dataset_meta))
    path = root / ENV_META_FILE
    if not path.is_file():
        raise ValueError(
            f"Dataset at {root} has no {ENV_META_FILE}, so its env is unknown; record it with "
            "datasets_scripts/collect_demos.py or convert it with datasets_scripts/convert_maniskill.py."
        )
    return json.loads(path.read_text())


def check_env_matches(dataset_meta: Any, env_cfg: Any) -> None:
    """Raise `ValueError` naming every difference between a dataset's recorded env and `env_cfg`.

    `dataset_meta`: LeRobotDataset / LeRobotDatasetMetadata / dataset root / sidecar dict.
    `env_cfg`: a `ManiSkillEnvConfig`. Privileged state only has to be present in the dataset when the env
    asks for it (a dataset with it still trains a policy that does not use it).
    """
    recorded = read_env_metadata(dataset_meta)
    wanted = env_metadata(env_cfg, source="env")
    flag = {"env_id": "task", "camera_size": "camera_height/--env.camera_width"}
    problems = []
    for key in MATCH_KEYS:
        if recorded.get(key) != wanted[key]:
            problems.append(
                f"{key}: dataset {recorded.get(key)!r} vs env {wanted[key]!r} (--env.{flag.get(key, key)})"
            )
    if wanted["privileged_state"] and not recorded.get("privileged_state", False):
        problems.append("privileged_state: env wants observation.environment_state, the dataset has none")
    if problems:
        raise ValueError(
            "Env does not match the dataset it is used with: "
            + "; ".join(problems)
            + ". Fix: set the env options to the dataset's values or use a dataset recorded in this env."
        )


@contextlib.contextmanager
def atomic_output_dir(final: str | Path) -> Iterator[Path]:
    """Yield a not-yet-existing temp path next to `final`; rename it to `final` on success,
    delete it on error.

    Raises `FileExistsError` up front when `final` exists (never overwrites or merges).
    """
    final = Path(final)
    if final.exists():
        raise FileExistsError(
            f"Output folder {final} already exists; pick another --root or remove it first."
        )
    # LeRobot creates the dataset root itself (it must not exist yet).
    with atomic_dir(final, create=False) as tmp:
        yield tmp


def abandon_dataset(ds: Any) -> None:
    """Stop a half-written dataset's encoders and writers (its folder is deleted afterwards)."""
    try:
        if ds.writer is not None:
            ds.writer.cancel_pending_videos()
        ds.finalize()
    except Exception:  # noqa: BLE001 - best effort: the folder is being discarded
        logger.debug("cleanup of an abandoned dataset failed", exc_info=True)
