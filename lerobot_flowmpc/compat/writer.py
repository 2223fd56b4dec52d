"""LeRobot's dataset writer from the inside: the module globals `save_episode` calls, the private hook that
builds its streaming video encoder and what the writer calls on that encoder, and its pending videos."""

from __future__ import annotations

import contextlib
import inspect
from collections.abc import Callable, Iterator
from typing import Any


@contextlib.contextmanager
def episode_write_shortcuts() -> Iterator[None]:
    """While active: LeRobot's writer skips `embed_images` for tables with no feature to embed (there the
    row-by-row `datasets` map returns the same table) and calls it as before otherwise; new
    `datasets.Dataset`s get a random fingerprint instead of a hash of their whole table (as `datasets` does
    itself when hashing fails). Both are module globals, swapped back on exit."""
    from datasets import arrow_dataset
    from datasets.features.features import require_storage_embed
    from datasets.fingerprint import generate_random_fingerprint

    from lerobot.datasets import dataset_writer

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


# What LeRobot's `DatasetWriter` calls on a streaming video encoder: method -> parameter names. It starts
# an episode at its first frame (start_episode(video_keys=, temp_dir=, depth_video_keys=)), feeds every
# video frame, and takes {video_key: (mp4 path, stats or None)} from finish_episode (stats in 0..255 units
# for RGB cameras, as `lerobot.datasets.compute_stats` names them).
STREAMING_ENCODER_METHODS: dict[str, tuple[str, ...]] = {
    "start_episode": ("video_keys", "temp_dir", "depth_video_keys"),
    "feed_frame": ("video_key", "image"),
    "finish_episode": (),
    "cancel_episode": (),
    "close": (),
}


def streaming_encoder_methods(cls: type) -> dict[str, tuple[str, ...] | None]:
    """{method of `STREAMING_ENCODER_METHODS`: its parameter names after self (None: no such method)}."""
    out: dict[str, tuple[str, ...] | None] = {}
    for name in STREAMING_ENCODER_METHODS:
        method = getattr(cls, name, None)
        out[name] = None if method is None else tuple(inspect.signature(method).parameters)[1:]
    return out


def uses_streaming_encoder(build: Callable[..., Any]) -> Callable[[type], type]:
    """Class decorator for a `LeRobotDataset` subclass: with `streaming_encoding=True` its video encoder is
    `build(fps=, rgb_encoder=, queue_maxsize=, encoder_threads=)` (an object with the methods of
    `STREAMING_ENCODER_METHODS`) instead of LeRobot's `StreamingVideoEncoder`. LeRobot builds it in the
    private static method `_build_streaming_encoder` (from `create`, `resume` and `__init__`); its
    `depth_encoder` argument is not passed on (such an encoder refuses depth cameras at start_episode)."""

    def decorate(cls: type) -> type:
        def build_streaming_encoder(
            fps: int, rgb_encoder: Any, depth_encoder: Any, encoder_queue_maxsize: int,
            encoder_threads: int | None
        ) -> Any:
            return build(
                fps=fps, rgb_encoder=rgb_encoder, queue_maxsize=encoder_queue_maxsize,
                encoder_threads=encoder_threads,
            )  # fmt: skip

        cls._build_streaming_encoder = staticmethod(build_streaming_encoder)
        return cls

    return decorate


def cancel_pending_videos(dataset: Any) -> None:
    """Stop a write-mode dataset's streaming encoding of the episode in progress, without flushing it."""
    if dataset.writer is not None:
        dataset.writer.cancel_pending_videos()
