"""How a dataset's camera frames are written (`WriterOptions`: codec, quality, keyframes, encoder threads,
PNG writer threads, streaming, video file size), shared by collection and conversion, and the output dataset
both dataset CLIs write (`DatasetOutputConfig`: `--dataset.repo_id`, `--dataset.root`, `--dataset.video`,
`--dataset.writer.<option>`, `--dataset.push_to_hub`, `--dataset.private`, named as in `lerobot-record`)."""

from __future__ import annotations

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
    """How `LeRobotDataset.create` writes camera frames (every field maps to one of its arguments).

    streaming=True hands frames to an encoder process per camera as they are added (`EpisodeVideoEncoder`:
    exact stats over every frame, no PNG round trip; fastest); False lets LeRobot stage PNG frames, encoded
    at save_episode (stats over sampled frames). video_file_mb: LeRobot appends each episode to a camera's
    video file by remuxing the whole file (about 22 us a frame), so the cost grows with the square of the
    episodes per file; LeRobot's default, 200 MB, holds ~1900 episodes of 50 128x128 frames, 0.5 MB about 5
    (100 converted episodes: 1-2 CPU-s less than with 2 MB; 1000 episodes make ~220 files per camera).
    """

    # Video codec: h264 (fast to encode), libsvtav1 (LeRobot's default, smaller files) or hevc.
    vcodec: str = "h264"
    # Video quality, lower = better and bigger; null: the codec's (h264 26, hevc 28, libsvtav1 30).
    crf: int | None = None
    # Encoder speed preset, an x264 name or SVT-AV1 0-13; null: the codec's (ultrafast, veryfast, 12).
    preset: str | int | None = None
    # Keyframe interval in frames (LeRobot's default: cheap random access in training).
    gop: int = 2
    # Threads per camera encoder (small frames: 1 is fastest); null: the codec decides.
    encoder_threads: int | None = 1
    # Threads writing PNG frames (images, or video frames staged without streaming); 0: synchronous.
    image_writer_threads: int = 4
    # Stream video frames to an encoder per camera as they are added; false: stage PNGs, encode per episode.
    streaming: bool = True
    # Start a new video file per camera once one reaches this many MB (small files keep appends cheap).
    video_file_mb: float = 0.5

    def __post_init__(self) -> None:
        if isinstance(self.preset, str) and self.preset.lstrip("-").isdigit():
            object.__setattr__(self, "preset", int(self.preset))  # SVT-AV1 presets are numbers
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


@dataclasses.dataclass
class DatasetOutputConfig:
    """The LeRobotDataset written (`--dataset.<field>`, named as in `lerobot-record`)."""

    # Dataset id (user/name): the id training loads it by, and the Hub repo of push_to_hub.
    repo_id: str = "local/maniskill_demos"
    # Folder the dataset is written to (required; it must not exist yet).
    root: str | None = None
    # Store camera frames as video files; false: as PNG images in the parquet files.
    video: bool = True
    # How camera frames are encoded and written (`--dataset.writer.vcodec=libsvtav1`, ...).
    writer: WriterOptions = dataclasses.field(default_factory=WriterOptions)
    # Upload the finished dataset to the Hugging Face Hub as repo_id.
    push_to_hub: bool = False
    # With push_to_hub: create a private repo.
    private: bool = False

    def validate(self) -> None:
        """Raise ValueError naming the flag when the output is not fully specified."""
        if not self.root:
            raise ValueError("--dataset.root is required: the new folder to write the dataset to")
        if not self.repo_id:
            raise ValueError("--dataset.repo_id must not be empty (user/name)")


__all__ = [
    "DEFAULT_CRF",
    "DEFAULT_PRESETS",
    "VCODECS",
    "DatasetOutputConfig",
    "WriterOptions",
]
