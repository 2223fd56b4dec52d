"""A streaming video encoder for 8-bit RGB cameras: frames are encoded as they arrive, one mp4 per camera and
episode, with exact per-channel value statistics.

- `StreamingEpisodeEncoder`: start_episode / feed_frame / finish_episode / cancel_episode / close. By
  default each camera encodes in its own forked process (frames pass through a shared-memory ring, one
  copy, no pickling), so the encoding runs truly beside the caller's Python; `processes=False` uses one
  thread per camera instead. A full queue blocks the caller: no frame is ever dropped.
- `uint8_channel_stats`: exact min, max, mean, std and quantiles of every channel from its 256 value counts
  (one `np.bincount` a frame instead of float copies and histograms).
- `VideoCodec`: the PyAV codec name, pixel format and options a camera is encoded with.

Only PyAV and NumPy: the dataset-facing adapter is `fast_writer.EpisodeVideoEncoder`.
"""

from __future__ import annotations

import contextlib
import mmap
import multiprocessing as mp
import queue
import shutil
import signal
import sys
import tempfile
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np

LEVELS = 256  # values of an 8-bit channel
# Quantiles `uint8_channel_stats` gives when none are named (1st, 10th, 50th, 90th, 99th percentiles).
QUANTILES: tuple[float, ...] = (0.01, 0.10, 0.50, 0.90, 0.99)


@dataclass(frozen=True)
class VideoCodec:
    """How PyAV encodes a camera: codec name (e.g. "h264", "libsvtav1"), pixel format, codec options."""

    name: str
    pix_fmt: str = "yuv420p"
    options: Mapping[str, str] = field(default_factory=dict)  # e.g. {"g": "2", "crf": "26"}


def uint8_channel_stats(
    counts: np.ndarray, num_frames: int, quantiles: Sequence[float] | None = None
) -> dict[str, np.ndarray]:
    """Exact per-channel stats of 8-bit images from value counts.

    counts: (C, 256) number of pixels of each channel with each value 0..255, over `num_frames` frames.
    Returns, in 0..255 units, each (C,): min, max, mean, std (population), one qNN per quantile (default
    `QUANTILES`: q01, q10, q50, q90, q99; the smallest value v with #pixels <= v >= q * #pixels, i.e. the
    inverse empirical CDF), and count (1,) = num_frames (images counted as frames).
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
    for q in QUANTILES if quantiles is None else quantiles:
        stats[f"q{int(q * 100):02d}"] = (cdf >= q * n[:, None]).argmax(axis=1).astype(np.float64)  # (C,)
    return stats


def as_hwc_uint8(image: Any) -> np.ndarray:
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

    def __init__(self, path: Path, fps: int, codec: VideoCodec):
        self.path, self.fps, self.codec = path, fps, codec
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
        self.stream = self.container.add_stream(self.codec.name, self.fps, options=dict(self.codec.options))
        self.stream.pix_fmt = self.codec.pix_fmt
        self.stream.width, self.stream.height = width, height
        self.stream.time_base = Fraction(1, self.fps)


class _CameraThread(threading.Thread):
    """Encodes the frames of one camera and one episode, taken from a queue, into `path`."""

    def __init__(self, path: Path, fps: int, codec: VideoCodec, maxsize: int):
        super().__init__(daemon=True)
        self.path = path
        self.video = _EpisodeEncoding(path, fps, codec)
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
        """Queue a frame (None: end of episode), waiting while the queue is full; raises if the thread
        died."""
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


def _camera_worker(conn: Any, ring: np.ndarray, free: Any, fps: int, codec: VideoCodec) -> None:
    """Body of a `_CameraProcess`: ("open", path) starts an episode, ("frame", slot) encodes ring[slot] and
    frees the slot, ("close",) / ("cancel",) end the episode and answer ("done", counts, n) or
    ("error", text), ("exit",) returns. Ctrl-C is left to the caller, which ends the process itself."""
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
            video, error = _EpisodeEncoding(Path(msg[1]), fps, codec), None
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

    A Python thread would share the GIL with the caller, and each of its many short PyAV calls waits
    for it; a process encodes truly beside the caller. Frames pass through a shared-memory ring of `slots`
    frames (one copy, no pickling), control messages through a pipe. The ring's shape is that of the first
    frame, when the process is forked; the child touches only PyAV, NumPy and its pipe."""

    def __init__(self, shape: tuple[int, ...], fps: int, codec: VideoCodec, slots: int):
        ctx = mp.get_context("fork")
        self.shape, self.slots, self.next_slot = tuple(shape), slots, 0
        self._shared = mmap.mmap(-1, slots * int(np.prod(shape)))  # anonymous MAP_SHARED: seen by the fork
        self.ring = np.frombuffer(self._shared, dtype=np.uint8).reshape(slots, *shape)  # (slots, H, W, C)
        self.free = ctx.Semaphore(slots)
        self.conn, child_conn = ctx.Pipe()
        self.proc = ctx.Process(
            target=_camera_worker, args=(child_conn, self.ring, self.free, fps, codec), daemon=True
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
            raise ValueError(f"camera frame has shape {img.shape}, "
                             f"but this dataset's frames are {self.shape}.")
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


class StreamingEpisodeEncoder:
    """Encodes the 8-bit RGB frames of every camera of an episode into one mp4 per camera, as they arrive.

    Each camera's frames are encoded beside the caller: by default in one forked process per camera, kept
    for the whole dataset (`_CameraProcess`, on Linux; `processes=False`, or another platform: one thread
    per camera and episode, which shares the GIL with the caller). `finish_episode` returns
    {video_key: (mp4 path, stats)} with `uint8_channel_stats` (of `quantiles`) over every frame. Frames are
    copied when queued (the caller may reuse its buffer); at most `queue_maxsize` frames per camera wait,
    more block the caller (never dropped).
    """

    def __init__(
        self,
        fps: int,
        codec: VideoCodec,
        queue_maxsize: int = 64,
        processes: bool = True,
        quantiles: Sequence[float] | None = None,
    ):
        self.fps = fps
        self.codec = codec
        self.queue_maxsize = max(1, queue_maxsize)
        self.quantiles = tuple(QUANTILES if quantiles is None else quantiles)
        # fork is safe for this child (PyAV and NumPy only) on Linux; elsewhere (macOS's system libraries,
        # Windows without fork) the thread encoder is used.
        self.processes = processes and sys.platform.startswith("linux")
        self._paths: dict[str, Path] = {}  # the episode in progress: video key -> its temp mp4
        self._threads: dict[str, _CameraThread] = {}  # thread mode: this episode's encoders
        self._procs: dict[str, _CameraProcess] = {}  # process mode: one per camera, kept across episodes
        self._opened: set[str] = set()  # process mode: cameras whose process started this episode's file

    def start_episode(self, video_keys: list[str], temp_dir: Path) -> None:
        """Start an episode (cancelling one in progress): each camera writes into its own temp folder under
        `temp_dir`."""
        self.cancel_episode()
        for key in video_keys:
            path = Path(tempfile.mkdtemp(dir=temp_dir)) / f"{key.replace('/', '_')}_streaming.mp4"
            self._paths[key] = path
            if not self.processes:
                thread = _CameraThread(path, self.fps, self.codec, self.queue_maxsize)
                thread.start()
                self._threads[key] = thread

    def feed_frame(self, video_key: str, image: Any) -> None:
        """Queue a copy of one camera frame (HWC or CHW, uint8 or float in [0, 1])."""
        if video_key not in self._paths:
            raise RuntimeError(f"No active episode for {video_key}; call start_episode() first.")
        img = as_hwc_uint8(image)
        if not self.processes:
            self._threads[video_key].put(img.copy() if img is image else img)  # the caller may reuse `image`
            return
        proc = self._procs.get(video_key)
        if proc is None:  # first frame of the dataset: its shape sizes the shared ring
            proc = _CameraProcess(img.shape, self.fps, self.codec, self.queue_maxsize)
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
                stats = None if counts is None else uint8_channel_stats(counts, num_frames, self.quantiles)
                results[key] = (path, stats)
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


__all__ = ["QUANTILES", "StreamingEpisodeEncoder", "VideoCodec", "as_hwc_uint8", "uint8_channel_stats"]
