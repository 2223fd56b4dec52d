"""How a dataset's camera frames are written (`WriterOptions`: codec, quality, keyframes, encoder threads,
PNG writer threads, streaming, video file size), shared by collection and conversion, and the flags both
dataset CLIs take for it (`add_writer_args`, `writer_options_from_args`), with the other output flags they
share (--image, --push_to_hub, --private)."""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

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


__all__ = [
    "DEFAULT_CRF",
    "DEFAULT_PRESETS",
    "VCODECS",
    "WriterOptions",
    "add_writer_args",
    "writer_options_from_args",
]
