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
"""

from __future__ import annotations

import contextlib
import logging
import queue
import shutil
import tempfile
import threading
from collections.abc import Iterator
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np
from datasets import arrow_dataset
from datasets.features.features import require_storage_embed
from datasets.fingerprint import generate_random_fingerprint
from lerobot.configs.video import RGBEncoderConfig, rgb_encoder_defaults
from lerobot.datasets import dataset_writer
from lerobot.datasets.compute_stats import DEFAULT_QUANTILES
from lerobot.datasets.lerobot_dataset import LeRobotDataset

logger = logging.getLogger(__name__)

LEVELS = 256  # values of an 8-bit channel


def uint8_channel_stats(
    counts: np.ndarray, num_frames: int, quantiles: list[float] | None = None
) -> dict[str, np.ndarray]:
    """Exact per-channel stats of 8-bit images from value counts.

    counts: (C, 256) number of pixels of each channel with each value 0..255, over `num_frames` frames.
    Returns LeRobot's image stat keys in 0..255 units, each (C,): min, max, mean, std (population),
    q01..q99 (the smallest value v with #pixels <= v >= q * #pixels, i.e. the inverse empirical CDF), and
    count (1,) = num_frames, as LeRobot's `compute_episode_stats` counts images.
    """
    counts = np.asarray(counts, dtype=np.int64)  # (C, 256)
    if counts.ndim != 2 or counts.shape[1] != LEVELS:
        raise ValueError(f"counts has shape {counts.shape}, expected (channels, {LEVELS}).")
    n = counts.sum(axis=1)  # (C,) pixels per channel
    if not (n > 0).all():
        raise ValueError("counts holds no pixel for some channel; nothing to compute stats over.")
    values = np.arange(LEVELS, dtype=np.float64)  # (256,)
    mean = counts @ values / n  # (C,)
    var = counts @ values**2 / n - mean**2  # (C,)
    seen = counts > 0  # (C, 256)
    stats = {
        "min": seen.argmax(axis=1).astype(np.float64),  # (C,) first value present
        "max": (LEVELS - 1 - seen[:, ::-1].argmax(axis=1)).astype(np.float64),  # (C,) last value present
        "mean": mean,
        "std": np.sqrt(np.maximum(var, 0.0)),
        "count": np.array([num_frames]),
    }
    cdf = np.cumsum(counts, axis=1)  # (C, 256)
    for q in DEFAULT_QUANTILES if quantiles is None else quantiles:
        stats[f"q{int(q * 100):02d}"] = (cdf >= q * n[:, None]).argmax(axis=1).astype(np.float64)  # (C,)
    return stats


def _as_hwc_uint8(image: Any) -> np.ndarray:
    """A camera frame as a contiguous HWC uint8 array (CHW is transposed, floats in [0, 1] scaled)."""
    img = np.asarray(image)
    if img.ndim != 3:
        raise ValueError(f"camera frame has shape {img.shape}, expected (H, W, 3) or (3, H, W).")
    if img.shape[0] in (1, 3) and img.shape[-1] not in (1, 3):
        img = img.transpose(1, 2, 0)  # (C, H, W) -> (H, W, C)
    if img.dtype != np.uint8:
        img = np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(img)


class _CameraThread(threading.Thread):
    """Encodes the frames of one camera and one episode, taken from a queue, into `path`."""

    def __init__(self, path: Path, fps: int, encoder: RGBEncoderConfig, threads: int | None, maxsize: int):
        super().__init__(daemon=True)
        self.path, self.fps, self.encoder, self.threads = path, fps, encoder, threads
        self.frames: queue.Queue = queue.Queue(maxsize=maxsize)
        self.cancelled = threading.Event()
        self.counts: np.ndarray | None = None  # (C, 256) value counts of every frame
        self.num_frames = 0
        self.error: BaseException | None = None

    def run(self) -> None:
        container = None
        try:
            while (img := self.frames.get()) is not None and not self.cancelled.is_set():
                if container is None:
                    container, stream = self._open(img.shape[0], img.shape[1])
                frame = av.VideoFrame.from_ndarray(img, format="rgb24")
                frame.pts, frame.time_base = self.num_frames, Fraction(1, self.fps)
                container.mux(stream.encode(frame))
                channels = img.shape[2]
                offsets = np.arange(channels) * LEVELS  # (C,) channel c counts values into bins c*256..
                flat = (img.reshape(-1, channels) + offsets).ravel()  # (H*W*C,) int
                counts = np.bincount(flat, minlength=channels * LEVELS).reshape(channels, LEVELS)
                self.counts = counts if self.counts is None else self.counts + counts
                self.num_frames += 1
            if container is not None and not self.cancelled.is_set():
                container.mux(stream.encode())  # flush delayed packets
        except BaseException as err:  # noqa: BLE001 - reported to the main thread
            self.error = err
        finally:
            if container is not None:
                with contextlib.suppress(Exception):
                    container.close()

    def _open(self, height: int, width: int) -> tuple[Any, Any]:
        container = av.open(str(self.path), "w")
        stream = container.add_stream(
            self.encoder.vcodec,
            self.fps,
            options=self.encoder.get_codec_options(self.threads, as_strings=True),
        )
        stream.pix_fmt = self.encoder.pix_fmt
        stream.width, stream.height = width, height
        stream.time_base = Fraction(1, self.fps)
        return container, stream

    def put(self, img: np.ndarray | None) -> None:
        """Queue a frame (None: end of episode), waiting while the queue is full; raises if the thread died."""
        while True:
            if self.error is not None or not self.is_alive():
                raise RuntimeError(f"Video encoder for {self.path.name} stopped: {self.error!r}")
            try:
                self.frames.put(img, timeout=0.5)
                return
            except queue.Full:
                continue


class EpisodeVideoEncoder:
    """Drop-in for LeRobot's `StreamingVideoEncoder` (same methods, same results) for 8-bit RGB cameras.

    One encoder thread per camera and episode (PyAV releases the GIL while encoding, so it runs beside the
    writer); `finish_episode` returns {video_key: (mp4 path, stats)} with `uint8_channel_stats` over every
    frame. Frames are copied when queued (the caller may reuse its buffer); at most `queue_maxsize` frames
    per camera wait, more block the caller (never dropped).
    """

    def __init__(
        self,
        fps: int,
        rgb_encoder: RGBEncoderConfig | None = None,
        queue_maxsize: int = 64,
        encoder_threads: int | None = None,
    ):
        self.fps = fps
        self.rgb_encoder = rgb_encoder or rgb_encoder_defaults()
        self.queue_maxsize = max(1, queue_maxsize)
        self.encoder_threads = encoder_threads
        self._threads: dict[str, _CameraThread] = {}

    def start_episode(
        self, video_keys: list[str], temp_dir: Path, depth_video_keys: list[str] | None = None
    ) -> None:
        """Start one encoder thread per camera, each writing into its own temp folder under `temp_dir`."""
        if depth_video_keys:
            raise ValueError(
                f"Depth cameras {depth_video_keys} are not supported by EpisodeVideoEncoder (8-bit RGB only); "
                "write them with streaming=False."
            )
        self.cancel_episode()
        for key in video_keys:
            path = Path(tempfile.mkdtemp(dir=temp_dir)) / f"{key.replace('/', '_')}_streaming.mp4"
            thread = _CameraThread(path, self.fps, self.rgb_encoder, self.encoder_threads, self.queue_maxsize)
            thread.start()
            self._threads[key] = thread

    def feed_frame(self, video_key: str, image: Any) -> None:
        """Queue a copy of one camera frame (HWC or CHW, uint8 or float in [0, 1])."""
        if video_key not in self._threads:
            raise RuntimeError(f"No active episode for {video_key}; call start_episode() first.")
        img = _as_hwc_uint8(image)
        self._threads[video_key].put(img.copy() if img is image else img)

    def finish_episode(self) -> dict[str, tuple[Path, dict[str, np.ndarray] | None]]:
        """Wait for every camera's video; -> {video_key: (mp4 path, stats in 0..255 units)}."""
        if not self._threads:
            raise RuntimeError("No active episode to finish.")
        threads, self._threads = self._threads, {}
        try:
            for thread in threads.values():
                thread.put(None)
            results = {}
            for key, thread in threads.items():
                thread.join()
                if thread.error is not None:
                    raise RuntimeError(f"Video encoder for {key} failed: {thread.error!r}") from thread.error
                stats = (
                    None if thread.counts is None else uint8_channel_stats(thread.counts, thread.num_frames)
                )
                results[key] = (thread.path, stats)
            return results
        except BaseException:
            self._stop(threads)
            raise

    def cancel_episode(self) -> None:
        """Stop the episode's encoder threads and delete their temp videos."""
        threads, self._threads = self._threads, {}
        self._stop(threads)

    @staticmethod
    def _stop(threads: dict[str, _CameraThread]) -> None:
        for thread in threads.values():
            thread.cancelled.set()
        for thread in threads.values():
            with contextlib.suppress(queue.Empty):
                while True:  # unblock a thread waiting on a full queue
                    thread.frames.get_nowait()
            with contextlib.suppress(queue.Full):
                thread.frames.put_nowait(None)
            thread.join(timeout=10)
            shutil.rmtree(thread.path.parent, ignore_errors=True)

    def close(self) -> None:
        """Cancel an episode still in progress."""
        self.cancel_episode()


@contextlib.contextmanager
def _episode_write_shortcuts() -> Iterator[None]:
    """While active: LeRobot's writer skips `embed_images` for tables with no feature to embed (there the
    row-by-row map returns the same table) and calls it as before otherwise; new `datasets.Dataset`s get a
    random fingerprint instead of a hash of their whole table."""
    embed_original = dataset_writer.embed_images
    fingerprint_original = arrow_dataset.generate_fingerprint

    def embed_images(dataset: Any) -> Any:
        if not any(require_storage_embed(ft) for ft in dataset.features.values()):
            return dataset
        return embed_original(dataset)

    def generate_fingerprint(dataset: Any) -> str:
        return generate_random_fingerprint()

    dataset_writer.embed_images = embed_images
    arrow_dataset.generate_fingerprint = generate_fingerprint
    try:
        yield
    finally:
        dataset_writer.embed_images = embed_original
        arrow_dataset.generate_fingerprint = fingerprint_original


class FastWriteDataset(LeRobotDataset):
    """`LeRobotDataset` whose streaming video encoder is `EpisodeVideoEncoder` and whose `save_episode`
    skips the no-op image embedding of tables without images and the fingerprinting of episode tables. Create it with `FastWriteDataset.create(...)`
    (same arguments); reading is LeRobot's."""

    @staticmethod
    def _build_streaming_encoder(
        fps: int,
        rgb_encoder: RGBEncoderConfig | None,
        depth_encoder: Any,
        encoder_queue_maxsize: int,
        encoder_threads: int | None,
    ) -> EpisodeVideoEncoder:
        return EpisodeVideoEncoder(
            fps=fps,
            rgb_encoder=rgb_encoder,
            queue_maxsize=encoder_queue_maxsize,
            encoder_threads=encoder_threads,
        )

    def save_episode(self, episode_data: dict | None = None, parallel_encoding: bool = True) -> None:
        with _episode_write_shortcuts():
            super().save_episode(episode_data, parallel_encoding)


__all__ = ["EpisodeVideoEncoder", "FastWriteDataset", "uint8_channel_stats"]
