"""``compat.column_cache``: LeRobotDataset windows from cached column tensors equal LeRobot's own, item for
item (padding at episode ends included), through pickling (as into a spawned DataLoader worker) too, with
the camera stored as video (left to LeRobot) or as PNG images (cached as uint8)."""

import pickle

import pytest
import torch

from lerobot_flowmpc.compat import column_cache
from lerobot_flowmpc.compat.shims import shim_problems

DELTAS = {"observation.state": [-1, 0], "action": [-1, 0, 1, 2, 3], "next.reward": [0, 1, 2],
          "observation.images.base_camera": [-1, 0]}  # in frames


def _items(ds) -> list[dict]:
    return [ds[i] for i in range(len(ds))]


def _assert_equal(a: list[dict], b: list[dict]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert sorted(x) == sorted(y)
        for key, value in x.items():
            if isinstance(value, torch.Tensor):
                assert value.dtype == y[key].dtype and torch.equal(value, y[key]), key
            else:
                assert value == y[key], key


@pytest.mark.parametrize("camera_as_video", [True, False], ids=["video", "png"])
def test_cached_reader_gives_lerobots_items_exactly(tiny_dataset, monkeypatch, camera_as_video):
    from lerobot.datasets import lerobot_dataset
    from lerobot.datasets.dataset_reader import DatasetReader
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = tiny_dataset(state_dim=5, with_camera=True, episode_len=6, n_episodes=2,
                           camera_as_video=camera_as_video)
    deltas = {k: [d / dataset.fps for d in v] for k, v in DELTAS.items()}
    plain = LeRobotDataset(dataset.repo_id, root=dataset.root, delta_timestamps=deltas)
    assert type(plain.reader) is DatasetReader
    monkeypatch.setattr(lerobot_dataset, "DatasetReader", lerobot_dataset.DatasetReader)  # undone afterwards
    assert column_cache.problem() is None and column_cache.enable_column_cache()
    cached = LeRobotDataset(dataset.repo_id, root=dataset.root, delta_timestamps=deltas)
    assert type(cached.reader).__name__ == "ColumnCachedReader"
    expected = _items(plain)
    assert any(bool(item["action_is_pad"].any()) for item in expected)  # episode ends are padded
    _assert_equal(_items(cached), expected)
    cached_keys = {k for k, v in cached.reader._flowmpc_columns[1].items() if v is not None}
    camera = set() if camera_as_video else {"observation.images.base_camera"}
    assert cached_keys == {"observation.state", "action", "next.reward"} | camera
    copy = pickle.loads(pickle.dumps(cached))  # a spawned worker's view: its class, no cache
    assert type(copy.reader) is type(cached.reader) and "_flowmpc_columns" not in copy.reader.__dict__
    _assert_equal(_items(copy), expected)


def test_the_cache_is_opt_in_and_its_target_is_checked(monkeypatch):
    from lerobot.datasets import lerobot_dataset

    monkeypatch.delenv(column_cache.ENV_FLAG, raising=False)
    before = lerobot_dataset.DatasetReader
    assert column_cache.enable_from_environment() is False and lerobot_dataset.DatasetReader is before
    assert not [p for p in shim_problems() if "column_cache" in p]
