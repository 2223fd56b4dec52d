"""A faster LeRobotDataset writer for 8-bit camera frames, plugged into LeRobot's own writer.

Where LeRobot 0.6.1's writer spends its time on 128x128 episodes of 50 frames (measured, see
`benchmarks/bench_convert.py`), and what this module does instead:
- The streaming encoder thread updates LeRobot's running quantile stats with every frame (float32 copy,
  5000-bin histograms per channel, re-binned in Python whenever min / max grow): about 4.6 ms a frame,
  six times the H.264 encoding itself (about 0.7 ms). `EpisodeVideoEncoder` encodes with the same
  `RGBEncoderConfig` (codec, CRF, preset, GOP, pixel format, threads) and counts each channel's 8-bit values
  instead (one `np.bincount`, about 0.1 ms), from which `uint8_channel_stats` gives exact min, max, mean,
  std and quantiles over every frame. Frames go to PyAV as the HWC uint8 arrays they are (no PIL round
  trip), and a full queue blocks instead of dropping frames.
- LeRobot's encoder is a thread, which shares the GIL with the writer: each of its many short PyAV calls
  waits for the writer's Python to let go. `EpisodeVideoEncoder` encodes in one forked process per camera
  instead (frames through a shared-memory ring): 100 converted episodes took 10.3 s instead of 11.4-11.9 s
  with the thread, on 2 cores.
- `save_episode` runs `embed_images`, a `datasets` map of `embed_table_storage` one row at a time (about
  2-3 ms a row), also when the table holds no image column (video datasets), where it rewrites the same
  table. `FastWriteDataset.save_episode` skips that call exactly when no feature needs embedding.
- `save_episode` builds each episode's table with `datasets.Dataset.from_dict`, which fingerprints it by
  pickling and hashing the whole table (about 15 ms an episode); the fingerprint only names cache files of
  later transforms, and the episode dataset is dropped right after its table is written. While
  `FastWriteDataset.save_episode` runs, it gets a random fingerprint instead, as `datasets` itself does
  when hashing fails.
The frame table written is the same table with the same features (tests/test_fast_writer.py); its schema
metadata just lacks the `datasets` cache fingerprint that LeRobot's no-op map leaves there.
Everything else (parquet layout, video concatenation, metadata, episode stats of the other features) is
LeRobot's writer, unchanged.

The encoder itself is `video_encoder.StreamingEpisodeEncoder` (no LeRobot in it); how it and the two
shortcuts reach into LeRobot and `datasets` is `lerobot_flowmpc.compat` (`uses_streaming_encoder`,
`episode_write_shortcuts`).
"""

from __future__ import annotations

from pathlib import Path

from lerobot.configs.video import RGBEncoderConfig, rgb_encoder_defaults
from lerobot.datasets.compute_stats import DEFAULT_QUANTILES
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_flowmpc import compat
from lerobot_flowmpc.datasets.video_encoder import StreamingEpisodeEncoder, VideoCodec, uint8_channel_stats


def video_codec(rgb_encoder: RGBEncoderConfig, encoder_threads: int | None = None) -> VideoCodec:
    """The PyAV settings LeRobot's `RGBEncoderConfig` stands for (codec, pixel format, options as strings)."""
    return VideoCodec(
        name=rgb_encoder.vcodec,
        pix_fmt=rgb_encoder.pix_fmt,
        options=rgb_encoder.get_codec_options(encoder_threads, as_strings=True),
    )


class EpisodeVideoEncoder(StreamingEpisodeEncoder):
    """Drop-in for LeRobot's `StreamingVideoEncoder` (same methods, same results) for 8-bit RGB cameras:
    `StreamingEpisodeEncoder` with an `RGBEncoderConfig` (default: LeRobot's) and LeRobot's stat quantiles.
    Depth cameras are refused at `start_episode`."""

    def __init__(
        self,
        fps: int,
        rgb_encoder: RGBEncoderConfig | None = None,
        queue_maxsize: int = 64,
        encoder_threads: int | None = None,
        processes: bool = True,
    ):
        self.rgb_encoder = rgb_encoder or rgb_encoder_defaults()
        self.encoder_threads = encoder_threads
        super().__init__(
            fps, video_codec(self.rgb_encoder, encoder_threads), queue_maxsize=queue_maxsize,
            processes=processes, quantiles=DEFAULT_QUANTILES,
        )  # fmt: skip

    def start_episode(
        self, video_keys: list[str], temp_dir: Path, depth_video_keys: list[str] | None = None
    ) -> None:
        """Start an episode: each camera writes into its own temp folder under `temp_dir`."""
        if depth_video_keys:
            raise ValueError(
                f"Depth cameras {depth_video_keys} are not supported by EpisodeVideoEncoder "
                "(8-bit RGB only); write them with streaming=False."
            )
        super().start_episode(video_keys, temp_dir)


@compat.uses_streaming_encoder(EpisodeVideoEncoder)
class FastWriteDataset(LeRobotDataset):
    """`LeRobotDataset` whose streaming video encoder is `EpisodeVideoEncoder` and whose `save_episode`
    skips the no-op image embedding of tables without images and the fingerprinting of episode tables.
    Create it with `FastWriteDataset.create(...)` (same arguments); reading is LeRobot's."""

    def save_episode(self, episode_data: dict | None = None, parallel_encoding: bool = True) -> None:
        with compat.episode_write_shortcuts():
            super().save_episode(episode_data, parallel_encoding)


__all__ = ["EpisodeVideoEncoder", "FastWriteDataset", "uint8_channel_stats", "video_codec"]
