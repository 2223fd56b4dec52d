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
"""

from __future__ import annotations

import contextlib
import logging
import mmap
import multiprocessing as mp
import queue
import shutil
import signal
import sys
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


class _EpisodeEncoding:
    """One camera's video of one episode, written to `path` as frames arrive, with 8-bit value counts."""

    def __init__(self, path: Path, fps: int, encoder: RGBEncoderConfig, threads: int | None):
        self.path, self.fps, self.encoder, self.threads = path, fps, encoder, threads
        self.container: Any = None
        self.stream: Any = None
        self.counts: np.ndarray | None = None  # (C, 256) value counts of every frame
        self.num_frames = 0

    def add(self, img: np.ndarray) -> None:
        """Encode one HWC uint8 frame and count its values."""
        if self.container is None:
            self._open(img.shape[0], img.shape[1])
        frame = av.VideoFrame.from_ndarray(img, format="rgb24")
        frame.pts, frame.time_base = self.num_frames, Fraction(1, self.fps)
        self.container.mux(self.stream.encode(frame))
        channels = img.shape[2]
        offsets = np.arange(channels) * LEVELS  # (C,) channel c counts values into bins c*256..
        flat = (img.reshape(-1, channels) + offsets).ravel()  # (H*W*C,) int
        counts = np.bincount(flat, minlength=channels * LEVELS).reshape(channels, LEVELS)
        self.counts = counts if self.counts is None else self.counts + counts
        self.num_frames += 1

    def close(self, flush: bool) -> None:
        """Flush delayed packets (when `flush`) and close the file."""
        if self.container is None:
            return
        try:
            if flush:
                self.container.mux(self.stream.encode())
        finally:
            container, self.container = self.container, None
            with contextlib.suppress(Exception):
                container.close()

    def _open(self, height: int, width: int) -> None:
        self.container = av.open(str(self.path), "w")
        self.stream = self.container.add_stream(
            self.encoder.vcodec,
            self.fps,
            options=self.encoder.get_codec_options(self.threads, as_strings=True),
        )
        self.stream.pix_fmt = self.encoder.pix_fmt
        self.stream.width, self.stream.height = width, height
        self.stream.time_base = Fraction(1, self.fps)


class _CameraThread(threading.Thread):
    """Encodes the frames of one camera and one episode, taken from a queue, into `path`."""

    def __init__(self, path: Path, fps: int, encoder: RGBEncoderConfig, threads: int | None, maxsize: int):
        super().__init__(daemon=True)
        self.path = path
        self.video = _EpisodeEncoding(path, fps, encoder, threads)
        self.frames: queue.Queue = queue.Queue(maxsize=maxsize)
        self.cancelled = threading.Event()
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            while (img := self.frames.get()) is not None and not self.cancelled.is_set():
                self.video.add(img)
            self.video.close(flush=not self.cancelled.is_set())
        except BaseException as err:  # noqa: BLE001 - reported to the main thread
            self.error = err
            self.video.close(flush=False)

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

    def finish(self) -> tuple[np.ndarray | None, int]:
        """End the episode; -> (value counts, number of frames)."""
        self.put(None)
        self.join()
        if self.error is not None:
            raise RuntimeError(f"Video encoder for {self.path.name} failed: {self.error!r}") from self.error
        return self.video.counts, self.video.num_frames

    def stop(self) -> None:
        """Drop the episode's remaining frames and end the thread."""
        self.cancelled.set()
        with contextlib.suppress(queue.Empty):
            while True:  # unblock a thread waiting on a full queue
                self.frames.get_nowait()
        with contextlib.suppress(queue.Full):
            self.frames.put_nowait(None)
        self.join(timeout=10)


def _camera_worker(conn: Any, ring: np.ndarray, free: Any, fps: int, encoder: RGBEncoderConfig,
                   threads: int | None) -> None:
    """Body of a `_CameraProcess`: ("open", path) starts an episode, ("frame", slot) encodes ring[slot] and
    frees the slot, ("close",) / ("cancel",) end the episode and answer ("done", counts, n) or
    ("error", text), ("exit",) returns. Ctrl-C is left to the writer, which ends the process itself."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    video: _EpisodeEncoding | None = None
    error: BaseException | None = None
    while True:
        msg = conn.recv()
        if msg[0] == "frame":
            try:
                if error is None and video is not None:
                    video.add(ring[msg[1]])
            except BaseException as err:  # noqa: BLE001 - reported at the end of the episode
                error = err
            finally:
                free.release()
        elif msg[0] == "open":
            video, error = _EpisodeEncoding(Path(msg[1]), fps, encoder, threads), None
        elif msg[0] in ("close", "cancel"):
            try:
                if video is not None:
                    video.close(flush=msg[0] == "close" and error is None)
            except BaseException as err:  # noqa: BLE001
                error = error or err
            done = video is not None and error is None
            conn.send(("done", video.counts, video.num_frames) if done else ("error", repr(error)))
            video = None
        elif msg[0] == "exit":
            return


class _CameraProcess:
    """Encodes one camera's frames in a forked process, episode after episode.

    A Python thread would share the GIL with LeRobot's writer, and each of its many short PyAV calls waits
    for it; a process encodes truly beside the writer. Frames pass through a shared-memory ring of `slots`
    frames (one copy, no pickling), control messages through a pipe. The ring's shape is that of the first
    frame, when the process is forked; the child touches only PyAV, NumPy and its pipe."""

    def __init__(self, shape: tuple[int, ...], fps: int, encoder: RGBEncoderConfig, threads: int | None,
                 slots: int):
        ctx = mp.get_context("fork")
        self.shape, self.slots, self.next_slot = tuple(shape), slots, 0
        self._shared = mmap.mmap(-1, slots * int(np.prod(shape)))  # anonymous MAP_SHARED: seen by the fork
        self.ring = np.frombuffer(self._shared, dtype=np.uint8).reshape(slots, *shape)  # (slots, H, W, C)
        self.free = ctx.Semaphore(slots)
        self.conn, child_conn = ctx.Pipe()
        self.proc = ctx.Process(
            target=_camera_worker, args=(child_conn, self.ring, self.free, fps, encoder, threads), daemon=True
        )
        self.proc.start()
        child_conn.close()
        self.path: Path | None = None

    def open(self, path: Path) -> None:
        self.path = path
        self._send(("open", str(path)))

    def put(self, img: np.ndarray) -> None:
        """Copy a frame into the ring (waiting while every slot is in use) and queue it."""
        if img.shape != self.shape:
            raise ValueError(f"camera frame has shape {img.shape}, but this dataset's frames are {self.shape}.")
        while not self.free.acquire(timeout=0.5):
            self._check_alive()
        self.ring[self.next_slot] = img
        self._send(("frame", self.next_slot))
        self.next_slot = (self.next_slot + 1) % self.slots

    def finish(self) -> tuple[np.ndarray | None, int]:
        """End the episode; -> (value counts, number of frames)."""
        reply = self._ask(("close",))
        if reply[0] == "error":
            raise RuntimeError(f"Video encoder for {self.path.name} failed: {reply[1]}")
        return reply[1], reply[2]

    def cancel(self) -> None:
        """End the episode without flushing it (the caller deletes the file)."""
        with contextlib.suppress(Exception):
            self._ask(("cancel",))

    def stop(self) -> None:
        """End the process."""
        with contextlib.suppress(Exception):
            self.conn.send(("exit",))
        self.proc.join(timeout=10)
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join()
        self.conn.close()

    def _send(self, msg: tuple) -> None:
        try:
            self.conn.send(msg)
        except OSError:  # broken pipe: the process is gone
            self.proc.join(timeout=1)
            self._check_alive()
            raise

    def _ask(self, msg: tuple) -> tuple:
        self._send(msg)
        while not self.conn.poll(0.5):
            self._check_alive()
        return self.conn.recv()

    def _check_alive(self) -> None:
        if not self.proc.is_alive():
            raise RuntimeError(f"Video encoder process stopped (exit code {self.proc.exitcode}).")


class EpisodeVideoEncoder:
    """Drop-in for LeRobot's `StreamingVideoEncoder` (same methods, same results) for 8-bit RGB cameras.

    Each camera's frames are encoded as they arrive, beside the writer: by default in one forked process per
    camera, kept for the whole dataset (`_CameraProcess`, on Linux; `processes=False`, or another platform:
    one thread per camera and episode, which shares the GIL with the writer). `finish_episode` returns
    {video_key: (mp4 path, stats)} with `uint8_channel_stats` over every frame. Frames are copied when
    queued (the caller may reuse its buffer); at most `queue_maxsize` frames per camera wait, more block the
    caller (never dropped).
    """

    def __init__(
        self,
        fps: int,
        rgb_encoder: RGBEncoderConfig | None = None,
        queue_maxsize: int = 64,
        encoder_threads: int | None = None,
        processes: bool = True,
    ):
        self.fps = fps
        self.rgb_encoder = rgb_encoder or rgb_encoder_defaults()
        self.queue_maxsize = max(1, queue_maxsize)
        self.encoder_threads = encoder_threads
        # fork is safe for this child (PyAV and NumPy only) on Linux; elsewhere (macOS's system libraries,
        # Windows without fork) the thread encoder is used.
        self.processes = processes and sys.platform.startswith("linux")
        self._paths: dict[str, Path] = {}  # the episode in progress: video key -> its temp mp4
        self._threads: dict[str, _CameraThread] = {}  # thread mode: this episode's encoders
        self._procs: dict[str, _CameraProcess] = {}  # process mode: one per camera, kept across episodes
        self._opened: set[str] = set()  # process mode: cameras whose process started this episode's file

    def start_episode(
        self, video_keys: list[str], temp_dir: Path, depth_video_keys: list[str] | None = None
    ) -> None:
        """Start an episode: each camera writes into its own temp folder under `temp_dir`."""
        if depth_video_keys:
            raise ValueError(
                f"Depth cameras {depth_video_keys} are not supported by EpisodeVideoEncoder (8-bit RGB only); "
                "write them with streaming=False."
            )
        self.cancel_episode()
        for key in video_keys:
            path = Path(tempfile.mkdtemp(dir=temp_dir)) / f"{key.replace('/', '_')}_streaming.mp4"
            self._paths[key] = path
            if not self.processes:
                thread = _CameraThread(path, self.fps, self.rgb_encoder, self.encoder_threads, self.queue_maxsize)
                thread.start()
                self._threads[key] = thread

    def feed_frame(self, video_key: str, image: Any) -> None:
        """Queue a copy of one camera frame (HWC or CHW, uint8 or float in [0, 1])."""
        if video_key not in self._paths:
            raise RuntimeError(f"No active episode for {video_key}; call start_episode() first.")
        img = _as_hwc_uint8(image)
        if not self.processes:
            self._threads[video_key].put(img.copy() if img is image else img)  # the caller may reuse `image`
            return
        proc = self._procs.get(video_key)
        if proc is None:  # first frame of the dataset: its shape sizes the shared ring
            proc = _CameraProcess(img.shape, self.fps, self.rgb_encoder, self.encoder_threads, self.queue_maxsize)
            self._procs[video_key] = proc
        if video_key not in self._opened:
            proc.open(self._paths[video_key])
            self._opened.add(video_key)
        proc.put(img)

    def finish_episode(self) -> dict[str, tuple[Path, dict[str, np.ndarray] | None]]:
        """Wait for every camera's video; -> {video_key: (mp4 path, stats in 0..255 units)}."""
        if not self._paths:
            raise RuntimeError("No active episode to finish.")
        try:
            results = {}
            for key, path in self._paths.items():
                if not self.processes:
                    counts, num_frames = self._threads[key].finish()
                elif key in self._opened:
                    counts, num_frames = self._procs[key].finish()
                else:  # no frame was fed
                    counts, num_frames = None, 0
                results[key] = (path, None if counts is None else uint8_channel_stats(counts, num_frames))
        except BaseException:
            self.cancel_episode()
            raise
        self._paths, self._threads, self._opened = {}, {}, set()
        return results

    def cancel_episode(self) -> None:
        """Stop the episode's encoding and delete its temp videos."""
        paths, threads, opened = self._paths, self._threads, self._opened
        self._paths, self._threads, self._opened = {}, {}, set()
        for thread in threads.values():
            thread.stop()
        for key in opened:
            self._procs[key].cancel()
        for path in paths.values():
            shutil.rmtree(path.parent, ignore_errors=True)

    def close(self) -> None:
        """Cancel an episode still in progress and end the encoder processes."""
        self.cancel_episode()
        procs, self._procs = self._procs, {}
        for proc in procs.values():
            proc.stop()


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
