"""The faster writer (`fast_writer`): exact 8-bit image stats, the streaming encoder (`video_encoder`, no
LeRobot in it), and files identical to LeRobot's own writer wherever the content does not depend on the
encoder."""

from __future__ import annotations

import ast
import json
import os
import signal
import sys
import time
from pathlib import Path

import av
import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from lerobot.configs.video import RGBEncoderConfig
from lerobot.datasets.compute_stats import DEFAULT_QUANTILES
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_flowmpc import compat
from lerobot_flowmpc.datasets import video_encoder
from lerobot_flowmpc.datasets.fast_writer import (
    EpisodeVideoEncoder,
    FastWriteDataset,
    uint8_channel_stats,
    video_codec,
)
from lerobot_flowmpc.datasets.video_encoder import VideoCodec

H, W = 24, 32
CAM = "observation.images.cam"


def _frames(n: int, seed: int) -> np.ndarray:
    """n smooth moving-gradient frames plus noise, (n, H, W, 3) uint8 covering most of 0..255."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:H, 0:W]
    base = np.stack([x * 8, y * 10, (x + y) * 4], axis=-1).astype(np.float64)  # (H, W, 3)
    out = [base + 6 * t + rng.normal(0, 8, base.shape) for t in range(n)]
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def _reference_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    px = frames.reshape(-1, frames.shape[-1]).astype(np.float64)  # (N*H*W, C)
    ref = {"min": px.min(0), "max": px.max(0), "mean": px.mean(0), "std": px.std(0)}
    for q in (0.01, 0.10, 0.50, 0.90, 0.99):
        ref[f"q{int(q * 100):02d}"] = np.quantile(px, q, axis=0, method="inverted_cdf")
    return ref


def _counts(frames: np.ndarray) -> np.ndarray:
    c = frames.shape[-1]
    return np.stack([np.bincount(frames[..., i].ravel(), minlength=256) for i in range(c)])  # (C, 256)


def test_uint8_channel_stats_equal_numpy():
    frames = _frames(7, seed=0)
    stats = uint8_channel_stats(_counts(frames), num_frames=7)
    ref = _reference_stats(frames)
    for key in ("min", "max", "q01", "q10", "q50", "q90", "q99"):
        np.testing.assert_array_equal(stats[key], ref[key], err_msg=key)  # exact: integer-valued
    np.testing.assert_allclose(stats["mean"], ref["mean"], rtol=1e-12)
    np.testing.assert_allclose(stats["std"], ref["std"], rtol=1e-9)
    np.testing.assert_array_equal(stats["count"], [7])
    # a constant image: min = max = every quantile, std 0
    const = uint8_channel_stats(_counts(np.full((2, 4, 4, 3), 200, np.uint8)), num_frames=2)
    assert (
        all((const[k] == 200).all() for k in ("min", "max", "mean", "q01", "q99")) and not const["std"].any()
    )
    with pytest.raises(ValueError, match=r"expected \(channels, 256\)"):
        uint8_channel_stats(np.zeros((3, 255)), 1)
    with pytest.raises(ValueError, match="no pixel"):
        uint8_channel_stats(np.zeros((3, 256)), 1)


def test_video_encoder_imports_no_lerobot_and_the_adapter_is_lerobots_encoder():
    tree = ast.parse(Path(video_encoder.__file__).read_text())
    imported = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert imported - set(sys.stdlib_module_names) == {"av", "numpy"}
    # what LeRobot's writer calls on its streaming encoder (compat checks LeRobot's side), LeRobot's quantiles
    assert compat.streaming_encoder_methods(EpisodeVideoEncoder) == compat.STREAMING_ENCODER_METHODS
    assert video_encoder.QUANTILES == tuple(DEFAULT_QUANTILES)
    enc = EpisodeVideoEncoder(fps=20,
                              rgb_encoder=RGBEncoderConfig(vcodec="h264", crf=23, g=2, preset="ultrafast"),
                              encoder_threads=1)  # fmt: skip
    assert enc.quantiles == tuple(DEFAULT_QUANTILES)
    assert enc.codec == VideoCodec("h264", "yuv420p",
                                   {"g": "2", "crf": "23", "preset": "ultrafast", "threads": "1"})
    assert video_codec(enc.rgb_encoder) == VideoCodec("h264", "yuv420p",
                                                      {"g": "2", "crf": "23", "preset": "ultrafast"})
    enc.close()


def _decode(path: Path) -> np.ndarray:
    with av.open(str(path)) as c:
        return np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])


@pytest.mark.parametrize("processes", [True, False], ids=["process", "thread"])
def test_episode_video_encoder_frames_stats_and_cleanup(tmp_path, processes):
    frames = _frames(9, seed=1)
    enc = EpisodeVideoEncoder(
        fps=20, rgb_encoder=RGBEncoderConfig(vcodec="h264", crf=18, g=2), queue_maxsize=2, processes=processes
    )
    enc.start_episode([CAM], tmp_path)
    for i, f in enumerate(frames):  # alternate HWC uint8 and CHW float input: the same frames
        enc.feed_frame(CAM, f if i % 2 else f.transpose(2, 0, 1).astype(np.float32) / 255.0)
    ((path, stats),) = enc.finish_episode().values()
    decoded = _decode(path).astype(float)
    assert decoded.shape == frames.shape
    err = np.abs(decoded[:, None] - frames[None]).mean(axis=(2, 3, 4))  # (decoded t, source s) mean error
    assert (err.argmin(axis=1) == np.arange(len(frames))).all()  # in order, none lost or repeated
    assert err.diagonal().max() < 8  # lossy H.264 (CRF 18, 4:2:0) on noisy gradients
    ref = _reference_stats(frames)
    for key in ("min", "max", "q50"):
        np.testing.assert_array_equal(stats[key], ref[key])
    np.testing.assert_allclose(stats["mean"], ref["mean"], rtol=1e-12)
    np.testing.assert_array_equal(stats["count"], [9])
    # a cancelled episode leaves no temp folder; a bad frame raises and stops the episode
    before = set(tmp_path.iterdir())
    enc.start_episode([CAM], tmp_path)
    enc.feed_frame(CAM, frames[0])
    enc.cancel_episode()
    assert set(tmp_path.iterdir()) == before
    with pytest.raises(RuntimeError, match="No active episode"):
        enc.feed_frame(CAM, frames[0])
    enc.start_episode([CAM], tmp_path)
    with pytest.raises(ValueError, match=r"expected \(H, W, 3\)"):
        enc.feed_frame(CAM, frames[0][0])
    enc.close()
    assert set(tmp_path.iterdir()) == before
    with pytest.raises(ValueError, match="Depth cameras"):
        enc.start_episode([CAM], tmp_path, depth_video_keys=[CAM])


def test_encoder_process_and_thread_write_the_same_episodes(tmp_path):
    """Two episodes through the encoder process (a ring of 2 slots, so the writer waits on it) and through
    the thread encoder: every frame, in order, and the same exact stats (H.264 bytes are not compared: x264
    itself does not always give the same bytes twice in one process); the encoder process ignores Ctrl-C
    (the writer ends it), and a dead encoder process is reported, not waited for."""
    episodes = [_frames(7, seed=2), _frames(5, seed=3)]
    out = {}
    for processes in (True, False):
        enc = EpisodeVideoEncoder(fps=20, rgb_encoder=RGBEncoderConfig(vcodec="h264", crf=18, g=2),
                                  queue_maxsize=2, processes=processes)
        out[processes] = []
        for e, frames in enumerate(episodes):
            (tmp_path / f"{processes}{e}").mkdir()
            enc.start_episode([CAM], tmp_path / f"{processes}{e}")
            for f in frames:
                enc.feed_frame(CAM, f)
            ((path, stats),) = enc.finish_episode().values()
            decoded = _decode(path).astype(float)
            assert decoded.shape == frames.shape
            err = np.abs(decoded[:, None] - frames[None]).mean(axis=(2, 3, 4))  # (decoded t, source s)
            assert (err.argmin(axis=1) == np.arange(len(frames))).all() and err.diagonal().max() < 8
            out[processes].append(stats)
        enc.close()
    for stats_p, stats_t in zip(out[True], out[False], strict=True):
        assert stats_p.keys() == stats_t.keys()
        for key in stats_p:
            np.testing.assert_array_equal(stats_p[key], stats_t[key])
    enc = EpisodeVideoEncoder(fps=20, queue_maxsize=2)
    enc.start_episode([CAM], tmp_path)
    enc.feed_frame(CAM, episodes[0][0])
    enc.finish_episode()  # the encoder process now waits for the next message
    (proc,) = enc._procs.values()
    os.kill(proc.proc.pid, signal.SIGINT)  # Ctrl-C reaches the whole process group: the encoder ignores it
    time.sleep(0.3)
    assert proc.proc.is_alive()
    enc.start_episode([CAM], tmp_path)
    enc.feed_frame(CAM, episodes[0][0])
    proc.proc.kill()
    proc.proc.join()
    with pytest.raises(RuntimeError, match="encoder process stopped"):
        for f in episodes[0]:  # the ring fills up; then the dead process is noticed
            enc.feed_frame(CAM, f)
        enc.finish_episode()
    enc.close()


FEATURES = {
    CAM: {"dtype": "video", "shape": (H, W, 3), "names": ["height", "width", "channels"]},
    "observation.state": {"dtype": "float32", "shape": (5,), "names": None},
    "action": {"dtype": "float32", "shape": (2,), "names": None},
    "next.success": {"dtype": "bool", "shape": (1,), "names": None},
}


def _write(cls: type[LeRobotDataset], root: Path, episodes: list[int], video_mb: float | None = None) -> None:
    ds = cls.create(
        repo_id="local/t", fps=20, features=FEATURES, root=root, streaming_encoding=True,
        encoder_queue_maxsize=64, rgb_encoder=RGBEncoderConfig(vcodec="h264", crf=23, g=2), encoder_threads=1,
        video_files_size_in_mb=video_mb,
    )  # fmt: skip
    rng = np.random.default_rng(2)
    for e, n in enumerate(episodes):
        frames = _frames(n, seed=10 + e)
        for t in range(n):
            ds.add_frame(
                {
                    CAM: frames[t],
                    "observation.state": rng.normal(size=5).astype(np.float32),
                    "action": rng.uniform(-1, 1, 2).astype(np.float32),
                    "next.success": np.array([t == n - 1]),
                    "task": "pick",
                }
            )
        ds.save_episode()
    ds.finalize()


def test_fast_writer_matches_lerobot_writer(tmp_path):
    episodes = [6, 9]
    _write(LeRobotDataset, tmp_path / "lerobot", episodes)
    _write(FastWriteDataset, tmp_path / "fast", episodes)
    a, b = tmp_path / "lerobot", tmp_path / "fast"
    # tasks and info: byte for byte the same files; the frame table: the same table and features (LeRobot's
    # no-op embedding map also leaves a `datasets` cache fingerprint in the schema metadata, ours does not)
    for rel in ("meta/tasks.parquet", "meta/info.json"):
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    ta, tb = (pq.read_table(r / "data/chunk-000/file-000.parquet") for r in (a, b))
    assert ta.equals(tb) and ta.schema.equals(tb.schema, check_metadata=False)
    ha, hb = (json.loads(t.schema.metadata[b"huggingface"]) for t in (ta, tb))
    assert ha.pop("fingerprint") and ha == hb
    # stats: every non-image feature identical; image stats exact (LeRobot's running histograms: close)
    sa, sb = (json.loads((r / "meta/stats.json").read_text()) for r in (a, b))
    assert sa.keys() == sb.keys()
    for key in sa.keys() - {CAM}:
        assert sa[key] == sb[key], key
    all_frames = np.concatenate([_frames(n, seed=10 + e) for e, n in enumerate(episodes)])
    ref = _reference_stats(all_frames)
    for stat in ("min", "max", "mean", "std"):
        np.testing.assert_allclose(np.ravel(sb[CAM][stat]) * 255, ref[stat], rtol=1e-9, err_msg=stat)
        np.testing.assert_allclose(np.ravel(sa[CAM][stat]), np.ravel(sb[CAM][stat]), atol=2e-3, err_msg=stat)
    eps = pd.read_parquet(b / "meta/episodes/chunk-000/file-000.parquet")
    for e, n in enumerate(episodes):  # per-episode image quantiles: exact over that episode's frames
        q50 = np.concatenate([np.ravel(v) for v in eps[f"stats/{CAM}/q50"].iloc[e]]).astype(float)  # (3,)
        np.testing.assert_allclose(q50 * 255, _reference_stats(_frames(n, seed=10 + e))["q50"], rtol=1e-12)
    # the videos decode to the same frame count, and read back through LeRobot
    ds = LeRobotDataset("local/t", root=b)
    assert len(ds) == sum(episodes) and ds[len(ds) - 1][CAM].shape == (3, H, W)
    assert [p.name for p in b.rglob("*.mp4")] == ["file-000.mp4"]


def test_fast_writer_small_video_files(tmp_path):
    """With a tiny video file size every episode starts a new file; frames still read back in order."""
    episodes = [5, 7, 6]
    _write(FastWriteDataset, tmp_path / "ds", episodes, video_mb=0.001)
    assert sorted(p.name for p in (tmp_path / "ds").rglob("*.mp4")) == [f"file-00{i}.mp4" for i in range(3)]
    ds = LeRobotDataset("local/t", root=tmp_path / "ds")
    start = 0
    for e, n in enumerate(episodes):
        src = _frames(n, seed=10 + e).astype(float)  # (n, H, W, 3)
        got = np.stack([ds[start + t][CAM].permute(1, 2, 0).numpy() * 255 for t in range(n)])
        err = np.abs(got[:, None] - src[None]).mean(axis=(2, 3, 4))  # (decoded t, source s)
        assert (err.argmin(axis=1) == np.arange(n)).all() and err.diagonal().max() < 8
        start += n
