"""Episode replay buffer that samples exactly like ``LeRobotDataset`` with ``delta_timestamps``.

Frames are stored flat, episode after episode. Sampling frame ``i`` with delta indices ``d`` gathers frames
``clamp(i + d, ep_start, ep_end - 1)`` and flags ``<key>_is_pad = i + d outside [ep_start, ep_end)``, the
rule of ``lerobot.datasets.dataset_reader._get_query_indices``; keys starting with ``observation.`` take
the policy's observation deltas, ``action`` its action deltas and ``next.reward`` its reward deltas
(``lerobot.datasets.factory.resolve_delta_timestamps``). Images are kept uint8 HWC and returned float
CHW in [0, 1], as the dataset returns decoded frames. A FlowMPC replay holds the frozen FM's latent
``observation.fm_latent`` of each frame instead of its images (``encode_images``), so updates never
re-encode: from a cached dataset's column, or encoded once when frames are added.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_PREFIX, REWARD

from lerobot_flowmpc.atomic import atomic_file
from lerobot_flowmpc.policies.flowmpc.latent_cache import FM_LATENT

IMAGE_PREFIX = f"{OBS_IMAGES}."  # the camera keys' common prefix (LeRobot's OBS_IMAGES)


def image_floats(images: torch.Tensor) -> torch.Tensor:
    """Stored uint8 frames (..., H, W, C) -> float (..., C, H, W) in [0, 1], as the dataset decodes them."""
    return images.movedim(-1, -3).float() / 255.0


def latent_from_images(frames: dict[str, np.ndarray], image_keys: list[str], encode, batch_size: int = 256):
    """(N, viz_dim) float32 latent of N replay-layout frames (state, uint8 images); ``encode`` maps raw
    frames {state (n, Ds), images (n, C, H, W) in [0, 1]} to (n, viz_dim) (``latent_cache.encode_frames``)."""
    keys = ([k for k in frames if k.startswith(OBS_PREFIX) and not k.startswith(IMAGE_PREFIX)]
            + list(image_keys))
    n = len(frames[image_keys[0]])
    out = []
    for s in range(0, n, batch_size):
        batch = {k: torch.from_numpy(np.ascontiguousarray(frames[k][s : s + batch_size])) for k in keys}
        batch.update({k: image_floats(batch[k]) for k in image_keys})  # (n, C, H, W)
        out.append(encode(batch).cpu().numpy())
    return np.concatenate(out).astype(np.float32)


class ReplayBuffer:
    """Growing store of whole episodes; the first ``n_expert_frames`` come from the offline dataset."""

    def __init__(self, keys: list[str]):
        self.keys = list(keys)
        self._chunks: dict[str, list[np.ndarray]] = {k: [] for k in self.keys}
        self._cache: dict[str, np.ndarray] | None = None
        self.episode_bounds: list[tuple[int, int]] = []  # [start, end) per episode
        self.n_expert_frames = 0
        self.n_expert_episodes = 0

    # ---- filling -------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self.episode_bounds[-1][1] if self.episode_bounds else 0

    @property
    def n_online_frames(self) -> int:
        return len(self) - self.n_expert_frames

    def add_episode(self, frames: dict[str, np.ndarray], expert: bool = False) -> None:
        """Append one episode: ``{key: (T, ...)}`` with the same T for every key."""
        missing = [k for k in self.keys if k not in frames]
        if missing:
            raise ValueError(f"episode lacks replay keys {missing}")
        lengths = {k: len(frames[k]) for k in self.keys}
        if len(set(lengths.values())) != 1 or 0 in lengths.values():
            raise ValueError(f"episode arrays must share one non-zero length, got {lengths}")
        if expert and self.n_online_frames > 0:
            raise ValueError("expert episodes must be added before online ones")
        n = next(iter(lengths.values()))
        start = len(self)
        for k in self.keys:
            self._chunks[k].append(np.ascontiguousarray(frames[k]))
        self._cache = None
        self.episode_bounds.append((start, start + n))
        if expert:
            self.n_expert_frames += n
            self.n_expert_episodes += 1

    def column(self, key: str) -> np.ndarray:
        """All frames of ``key`` as one array (N, ...)."""
        if self._cache is None:
            self._cache = {k: np.concatenate(v) if v else np.zeros((0,)) for k, v in self._chunks.items()}
            self._chunks = {k: [v] if len(v) else [] for k, v in self._cache.items()}
        return self._cache[key]

    # ---- sampling ------------------------------------------------------------------------------
    def _episode_of_frame(self) -> tuple[np.ndarray, np.ndarray]:
        starts = np.empty(len(self), dtype=np.int64)
        ends = np.empty(len(self), dtype=np.int64)
        for s, e in self.episode_bounds:
            starts[s:e], ends[s:e] = s, e
        return starts, ends

    @staticmethod
    def delta_indices_for(key: str, obs: list[int] | None, act: list[int] | None, rew: list[int] | None):
        """The delta indices LeRobot gives ``key`` (observation / action / reward deltas; else none)."""
        if key.startswith(OBS_PREFIX):
            return obs
        if key == ACTION:
            return act
        if key == REWARD:
            return rew
        return None

    def sample(
        self,
        batch_size: int,
        generator: torch.Generator,
        observation_delta_indices: list[int] | None = None,
        action_delta_indices: list[int] | None = None,
        reward_delta_indices: list[int] | None = None,
        expert_fraction: float | None = None,
    ) -> dict[str, torch.Tensor]:
        """A batch like a ``DataLoader`` over ``LeRobotDataset(delta_timestamps=...)`` would give.

        ``expert_fraction``: share of the batch drawn from the expert frames (the rest from online frames);
        None samples uniformly over all frames.
        """
        if len(self) == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = self._sample_indices(batch_size, generator, expert_fraction)  # (B,)
        return self.gather(idx, observation_delta_indices, action_delta_indices, reward_delta_indices)

    def _sample_indices(self, batch_size: int, generator: torch.Generator, expert_fraction: float | None):
        n_exp, n_on = self.n_expert_frames, self.n_online_frames
        if expert_fraction is None or n_exp == 0 or n_on == 0:
            return torch.randint(0, len(self), (batch_size,), generator=generator).numpy()
        n_from_exp = int(round(expert_fraction * batch_size))
        exp_idx = torch.randint(0, n_exp, (n_from_exp,), generator=generator)
        on_idx = n_exp + torch.randint(0, n_on, (batch_size - n_from_exp,), generator=generator)
        return torch.cat([exp_idx, on_idx]).numpy()

    def gather(self, idx: np.ndarray, obs_d=None, act_d=None, rew_d=None) -> dict[str, torch.Tensor]:
        """Frames ``idx`` (B,) with their delta-index windows and ``_is_pad`` masks."""
        starts, ends = self._episode_of_frame()
        ep_start, ep_end = starts[idx], ends[idx]  # (B,)
        out: dict[str, torch.Tensor] = {}
        for key in self.keys:
            col = self.column(key)
            deltas = self.delta_indices_for(key, obs_d, act_d, rew_d)
            if deltas is None:
                values = col[idx]  # (B, ...)
            else:
                q = idx[:, None] + np.asarray(deltas)[None, :]  # (B, D)
                pad = (q < ep_start[:, None]) | (q >= ep_end[:, None])  # (B, D)
                q = np.clip(q, ep_start[:, None], ep_end[:, None] - 1)  # (B, D)
                values = col[q]  # (B, D, ...)
                out[f"{key}_is_pad"] = torch.from_numpy(pad)
            t = torch.from_numpy(np.ascontiguousarray(values))
            if key.startswith(IMAGE_PREFIX):
                t = image_floats(t)  # (..., H, W, C) uint8 -> (..., C, H, W) in [0, 1]
            out[key] = t
        out["index"] = torch.from_numpy(idx)
        return out

    def encode_images(self, image_keys: list[str], encode, batch_size: int = 256) -> None:
        """Replace the image columns by the latent of every frame (``latent_from_images``), encoded once."""
        cols = {k: self.column(k) for k in self.keys}
        cols[FM_LATENT] = latent_from_images(cols, image_keys, encode, batch_size)
        self.keys = [k for k in self.keys if k not in image_keys and k != FM_LATENT] + [FM_LATENT]
        self._cache = {k: cols[k] for k in self.keys}
        self._chunks = {k: [v] for k, v in self._cache.items()}

    # ---- persistence ---------------------------------------------------------------------------
    def save(self, directory: Path) -> None:
        """Write ``replay.npz`` + ``replay.json`` into ``directory`` (the caller renames it into place)."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        arrays = {f"col{i}": self.column(k) for i, k in enumerate(self.keys)}
        arrays["episode_bounds"] = np.asarray(self.episode_bounds, dtype=np.int64).reshape(-1, 2)
        with atomic_file(directory / "replay.npz") as tmp:  # its name ends in .npz: np.savez keeps it
            np.savez(tmp, **arrays)
        meta = {"keys": self.keys, "n_expert_frames": self.n_expert_frames,
                "n_expert_episodes": self.n_expert_episodes, "n_frames": len(self)}
        (directory / "replay.json").write_text(json.dumps(meta, indent=2))

    @classmethod
    def load(cls, directory: Path) -> ReplayBuffer:
        """The buffer ``save`` wrote; ValueError naming the file when it is truncated or corrupt."""
        directory = Path(directory)
        if not (directory / "replay.npz").is_file():
            raise FileNotFoundError(f"no replay.npz in {directory}")
        meta = json.loads((directory / "replay.json").read_text())
        buf = cls(meta["keys"])
        try:
            with np.load(directory / "replay.npz") as data:
                buf._cache = {k: data[f"col{i}"] for i, k in enumerate(buf.keys)}
                bounds = data["episode_bounds"]  # (E, 2)
        except (OSError, EOFError, KeyError, ValueError, zipfile.BadZipFile) as e:
            raise ValueError(f"{directory / 'replay.npz'} is truncated or corrupt ({e})") from e
        buf._chunks = {k: [v] for k, v in buf._cache.items()}
        buf.episode_bounds = [tuple(map(int, b)) for b in bounds]
        buf.n_expert_frames = int(meta["n_expert_frames"])
        buf.n_expert_episodes = int(meta["n_expert_episodes"])
        if len(buf) != meta["n_frames"]:
            raise ValueError(
                f"replay in {directory} is inconsistent: {len(buf)} frames vs {meta['n_frames']}"
            )
        return buf


def replay_from_dataset(dataset, keys: list[str], image_keys: list[str] = (), encode=None) -> ReplayBuffer:
    """Preload a ``LeRobotDataset``'s episodes (as expert data); video frames are decoded once. A
    ``observation.fm_latent`` key is the dataset's cached column, or else the ``image_keys`` frames encoded
    once by ``encode`` (see ``latent_from_images``)."""
    if FM_LATENT in keys and FM_LATENT not in dataset.meta.features:
        buf = replay_from_dataset(dataset, [k for k in keys if k != FM_LATENT] + list(image_keys))
        buf.encode_images(list(image_keys), encode)
        buf.keys = list(keys)  # the same columns, in the order asked for
        return buf
    missing = [k for k in keys if k not in dataset.meta.features]
    if missing:
        raise ValueError(
            f"dataset {dataset.repo_id} lacks features {missing} the policy trains on: record it with "
            "flowmpc-collect (it writes next.reward, next.done and next.success)"
        )
    video_keys = [k for k in keys if k in dataset.meta.video_keys or k in dataset.meta.image_keys]
    plain = [k for k in keys if k not in video_keys]
    table = dataset.hf_dataset.with_format("numpy")
    cols = {}
    for k in plain:
        dtype = bool if dataset.meta.features[k]["dtype"] == "bool" else np.float32
        cols[k] = np.stack(table[k]).astype(dtype)
        if tuple(dataset.meta.features[k]["shape"]) == (1,) and not k.startswith(OBS_PREFIX) and k != ACTION:
            cols[k] = cols[k].reshape(len(cols[k]))  # (N, 1) -> (N,): scalar per frame
    if video_keys:
        frames = {k: [] for k in video_keys}
        for i in tqdm(range(len(dataset)), desc="decoding dataset frames into the replay", leave=False):
            item = dataset[i]
            for k in video_keys:
                img = (item[k].movedim(-3, -1) * 255.0).round().clamp(0, 255).to(torch.uint8)  # (H, W, C)
                frames[k].append(img.numpy())
        cols.update({k: np.stack(v) for k, v in frames.items()})
    ep_index = np.asarray(table["episode_index"]).reshape(-1)
    buf = ReplayBuffer(keys)
    for ep in np.unique(ep_index):
        sel = np.nonzero(ep_index == ep)[0]
        buf.add_episode({k: cols[k][sel] for k in keys}, expert=True)
    return buf
