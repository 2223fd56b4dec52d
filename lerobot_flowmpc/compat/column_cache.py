"""Faster ``LeRobotDataset`` windows: the columns a delta-timestamp query reads, kept as tensors.

For every item with ``delta_timestamps`` LeRobot's ``DatasetReader._query_hf_dataset`` indexes the
`datasets` table once per key; each of those indexings deep-copies the table's features (measured: about 87%
of an item's time on a state dataset, 64 items profiled), and a PNG camera key decodes its frames again at
every query. ``ColumnCachedReader`` answers the same query from a tensor copy of each numeric column and of
each RGB image column (as uint8, converted to float32 / 255 per query exactly as LeRobot's ``ToTensor``),
made once per reader on first use: the same values, dtypes and shapes (tested against LeRobot's own reader,
``torch.equal``; an image column whose frames do not round-trip exactly through uint8 is left to LeRobot).
Video keys, depth images and padding go through LeRobot's code unchanged.

``enable_column_cache()`` makes ``LeRobotDataset`` build this reader (one module global of
``lerobot.datasets.lerobot_dataset``). It is opt-in: ``FLOWMPC_COLUMN_CACHE=1`` in the environment of
``lerobot-train`` (the plugin enables it when LeRobot loads it), or a call in Python. Memory: one copy of
the queried columns per process (DataLoader workers included), e.g. about 0.2 MB for 3000 frames of a 42-D
state and 490 MB for 10000 frames of a 128x128 camera. A reader pickled into a worker carries its class, so
spawned workers use it too; the cache itself is not pickled, each process builds its own.
"""

from __future__ import annotations

import os
from typing import Any

ENV_FLAG = "FLOWMPC_COLUMN_CACHE"
# Rows decoded at a time while an image column is copied into the cache.
IMAGE_CHUNK = 500


def _reader_class() -> type:
    from lerobot.datasets.dataset_reader import DatasetReader

    return DatasetReader


def _make_cached_class() -> type:
    import torch

    base = _reader_class()

    class ColumnCachedReader(base):
        """``DatasetReader`` whose delta-timestamp queries of numeric keys index cached column tensors."""

        def _cached_columns(self) -> dict[str, Any]:
            cache = self.__dict__.get("_flowmpc_columns")
            if cache is None or cache[0] is not self.hf_dataset:  # built anew when the table is reloaded
                cache = self.__dict__["_flowmpc_columns"] = (self.hf_dataset, {})
            return cache[1]

        def _query_hf_dataset(self, query_indices: dict[str, list[int]]) -> dict:
            columns = self._cached_columns()
            cached = {k: v for k, v in query_indices.items() if self._cacheable(k, columns)}
            result = super()._query_hf_dataset({k: v for k, v in query_indices.items() if k not in cached})
            for key, q_idx in cached.items():
                rel = (q_idx if self._absolute_to_relative_idx is None
                       else [self._absolute_to_relative_idx[i] for i in q_idx])
                rows = columns[key][rel]  # (len(q_idx), *shape), as torch.stack of the rows
                is_image = self._meta.features[key]["dtype"] == "image"
                result[key] = rows.to(torch.float32).div(255) if is_image else rows  # as LeRobot's ToTensor
            return result

        def _cacheable(self, key: str, columns: dict[str, Any]) -> bool:
            """Whether ``key`` is answered from the cache (building its column on first use)."""
            if key not in columns:
                feature = self._meta.features.get(key)
                if feature is None or feature["dtype"] == "video" or key in self._meta.depth_keys:
                    columns[key] = None
                elif feature["dtype"] == "image":
                    columns[key] = self._image_column(key)
                else:
                    columns[key] = torch.stack(list(self.hf_dataset[key]))  # (N, *shape)
            return columns[key] is not None

        def _image_column(self, key: str) -> torch.Tensor | None:
            """(N, C, H, W) uint8 frames of an RGB image column; None if one does not round-trip exactly."""
            chunks = []
            for start in range(0, len(self.hf_dataset), IMAGE_CHUNK):
                rows = list(range(start, min(start + IMAGE_CHUNK, len(self.hf_dataset))))
                frames = torch.stack(list(self.hf_dataset[key][rows]))  # (n, C, H, W) float32 in [0, 1]
                as_uint8 = frames.mul(255).round().to(torch.uint8)
                if not torch.equal(as_uint8.to(torch.float32).div(255), frames):
                    return None
                chunks.append(as_uint8)
            return torch.cat(chunks)

        def __getstate__(self) -> dict:
            state = self.__dict__.copy()
            state.pop("_flowmpc_columns", None)  # each process builds its own
            return state

    ColumnCachedReader.__module__ = __name__
    ColumnCachedReader.__qualname__ = "ColumnCachedReader"
    return ColumnCachedReader


def __getattr__(name: str) -> Any:
    """``ColumnCachedReader`` is built on first access (LeRobot is imported only then)."""
    if name == "ColumnCachedReader":
        cls = _make_cached_class()
        globals()[name] = cls
        return cls
    raise AttributeError(name)


def problem() -> str | None:
    """What in the installed LeRobot the cache no longer finds where it expects it, or None."""
    import inspect

    from lerobot.datasets import lerobot_dataset

    if getattr(lerobot_dataset, "DatasetReader", None) is None:
        return "lerobot.datasets.lerobot_dataset no longer imports DatasetReader"
    params = tuple(inspect.signature(_reader_class()._query_hf_dataset).parameters)
    if params != ("self", "query_indices"):
        return f"DatasetReader._query_hf_dataset takes {params}, not ('self', 'query_indices')"
    return None


def enable_column_cache() -> bool:
    """Make ``LeRobotDataset`` use ``ColumnCachedReader``; False (and a one-line warning) when LeRobot has
    changed where the cache reaches into."""
    import warnings

    from lerobot.datasets import lerobot_dataset

    why = problem()
    if why is not None:
        warnings.warn(f"{ENV_FLAG}: not enabled ({why}); LeRobot's own reader is used", stacklevel=2)
        return False
    lerobot_dataset.DatasetReader = __getattr__("ColumnCachedReader")
    return True


def enable_from_environment() -> bool:
    """``enable_column_cache()`` when ``FLOWMPC_COLUMN_CACHE=1`` is set (called on plugin load)."""
    return os.environ.get(ENV_FLAG, "") == "1" and enable_column_cache()
