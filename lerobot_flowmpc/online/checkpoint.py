"""Checkpoints of online training and the online episodes written as a dataset.

A checkpoint ``checkpoints/<env_steps>/`` is LeRobot's layout (``pretrained_model/`` loadable by
``lerobot-eval``, ``training_state/`` with the optimizer and scheduler) plus, in ``training_state/``, the
replay, the run's counters and its random generators; it is written to a temporary folder and renamed, and
``checkpoints/last`` points at the newest, so a killed run resumes from the last complete one.
"""

import json
import zipfile
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from lerobot.common.train_utils import load_training_state, save_training_state
from lerobot.configs.policies import PreTrainedConfig
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import (
    CHECKPOINTS_DIR,
    LAST_CHECKPOINT_LINK,
    PRETRAINED_MODEL_DIR,
    TRAINING_STATE_DIR,
)

from lerobot_flowmpc.atomic import atomic_dir, atomic_symlink, remove_stale_temps_in
from lerobot_flowmpc.online.config import OnlineTrainConfig
from lerobot_flowmpc.online.replay import IMAGE_PREFIX, ReplayBuffer
from lerobot_flowmpc.paths import check_writable_dir
from lerobot_flowmpc.policies.flowmpc.latent_cache import FM_LATENT, write_latent_metadata

ONLINE_STATE = "online_state.json"
GENERATOR_STATE = "online_generators.safetensors"
CONFIG_NAME = "online_train_config.json"
# Files a resume reads, beside LeRobot's own (checked too: every *.safetensors and *.json of the checkpoint).
REQUIRED_FILES = (
    f"{PRETRAINED_MODEL_DIR}/model.safetensors",
    f"{PRETRAINED_MODEL_DIR}/config.json",
    f"{TRAINING_STATE_DIR}/replay.npz",
    f"{TRAINING_STATE_DIR}/replay.json",
    f"{TRAINING_STATE_DIR}/{ONLINE_STATE}",
    f"{TRAINING_STATE_DIR}/{GENERATOR_STATE}",
)


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__


def corrupt_checkpoint_error(ckpt: Path, path: Path, problem: str) -> SystemExit:
    """The one-line error for a checkpoint file that cannot be read, with the way back to a good one."""
    ckpt = ckpt.resolve()
    last = ckpt.parent / LAST_CHECKPOINT_LINK
    older = sorted(p.name for p in ckpt.parent.iterdir()
                   if p.is_dir() and p.name.isdigit() and p.name < ckpt.name)  # zero-padded env steps
    back = (f"delete {ckpt} and point {last} at the previous checkpoint (ln -sfn {older[-1]} {last})"
            if older else f"delete {ckpt} (there is no earlier checkpoint)")
    return SystemExit(f"checkpoint file {path} is {problem}: {back}, or start a new --output_dir")


def check_checkpoint_files(ckpt: Path) -> None:
    """SystemExit naming the first file of ``ckpt`` that is missing, truncated or corrupt: headers of every
    ``*.safetensors`` (their size must match), every ``*.json``, and the zip directory of ``replay.npz``;
    cheap (tensor data is read later, where a bad CRC of the replay is reported the same way)."""
    ckpt = ckpt.resolve()
    for rel in REQUIRED_FILES:
        if not (ckpt / rel).is_file():
            raise corrupt_checkpoint_error(ckpt, ckpt / rel, "missing")
    for path in sorted(ckpt.rglob("*")):
        try:
            if path.suffix == ".safetensors":
                with safe_open(str(path), framework="pt"):
                    pass
            elif path.suffix == ".json":
                json.loads(path.read_text())
            elif path.suffix == ".npz":
                with zipfile.ZipFile(path):
                    pass
        except Exception as e:  # noqa: BLE001 - each reader has its own error types; all mean a bad file
            raise corrupt_checkpoint_error(ckpt, path, f"truncated or corrupt ({_one_line(e)})") from None


def prepare_run_dir(cfg: OnlineTrainConfig) -> Path:
    """``checkpoints/last`` of the run, checked against ``--resume``. Resuming removes the temporary folders
    a kill during a save left behind, checks the checkpoint's files (``check_checkpoint_files``) and reads
    ``cfg.policy`` from that checkpoint."""
    output_dir = Path(cfg.output_dir)
    last_ckpt = output_dir / CHECKPOINTS_DIR / LAST_CHECKPOINT_LINK
    if cfg.resume:
        if not last_ckpt.is_dir():
            raise SystemExit(f"--resume=true but {last_ckpt} does not exist: start without --resume")
        remove_stale_temps_in(output_dir / CHECKPOINTS_DIR)  # left by a kill during a save
        check_checkpoint_files(last_ckpt)
        cfg.policy = PreTrainedConfig.from_pretrained(last_ckpt / PRETRAINED_MODEL_DIR)
        cfg.policy.pretrained_path = last_ckpt / PRETRAINED_MODEL_DIR
    elif last_ckpt.exists():
        raise SystemExit(f"{output_dir} already holds checkpoints: pass --resume=true or a new --output_dir")
    check_writable_dir(output_dir)  # before the dataset, the policy and the envs are loaded
    return last_ckpt


def save_online_checkpoint(
    cfg: OnlineTrainConfig, counters: dict, policy, preprocessor, postprocessor, optimizer, scheduler,
    replay: ReplayBuffer, generators: dict[str, torch.Generator],
) -> Path:
    """Write checkpoints/<env_steps>/ via a temp folder + rename; point checkpoints/last at it."""
    root = Path(cfg.output_dir) / CHECKPOINTS_DIR
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"{counters['env_steps']:06d}"
    with atomic_dir(final, replace=True) as tmp:
        pretrained = tmp / PRETRAINED_MODEL_DIR
        policy.save_pretrained(pretrained)
        preprocessor.save_pretrained(pretrained)
        postprocessor.save_pretrained(pretrained)
        with open(pretrained / CONFIG_NAME, "w") as f:
            json.dump(cfg.to_dict(), f, indent=2, default=str)
        save_training_state(tmp, counters["updates"], optimizer, scheduler)
        state_dir = tmp / TRAINING_STATE_DIR
        replay.save(state_dir)
        save_file({k: g.get_state() for k, g in generators.items()}, str(state_dir / GENERATOR_STATE))
        (state_dir / ONLINE_STATE).write_text(json.dumps(counters, indent=2))
    atomic_symlink(final.name, root / LAST_CHECKPOINT_LINK)
    return final


def load_online_checkpoint(ckpt: Path, optimizer, scheduler, generators: dict[str, torch.Generator]):
    """Restore ``ckpt``'s optimizer, scheduler and generator states (generators in place); returns
    ``(counters, optimizer, scheduler, replay)``."""
    state_dir = ckpt / TRAINING_STATE_DIR
    upd, optimizer, scheduler = load_training_state(ckpt, optimizer, scheduler)
    counters = json.loads((state_dir / ONLINE_STATE).read_text())
    if counters["updates"] != upd:
        raise SystemExit(
            f"checkpoint {ckpt.resolve()} is inconsistent: {upd} vs {counters['updates']} updates"
        )
    try:
        replay = ReplayBuffer.load(state_dir)
    except ValueError as e:  # a bad CRC or array in replay.npz, or replay.json not matching it
        problem = f"truncated or corrupt ({_one_line(e.__cause__ or e)})"
        raise corrupt_checkpoint_error(ckpt, state_dir.resolve() / "replay.npz", problem) from None
    for k, s in load_file(str(state_dir / GENERATOR_STATE)).items():
        generators[k].set_state(s)
    return counters, optimizer, scheduler, replay


def write_rollouts_dataset(
    cfg: OnlineTrainConfig, replay: ReplayBuffer, ds_meta, latent_meta: dict | None = None
) -> Path | None:
    """The online episodes of the replay as a LeRobotDataset at output_dir/online_rollouts (atomic); a
    replay holding the FM latent gives a cached dataset (the latent, its ``latent_meta`` sidecar, no
    images)."""
    if replay.n_online_frames == 0:
        return None
    out = Path(cfg.output_dir) / "online_rollouts"
    features = {}
    for key in replay.keys:
        if key == FM_LATENT and key not in ds_meta.features:
            ft = {"dtype": "float32", "shape": replay.column(key).shape[1:], "names": None}
        else:
            ft = dict(ds_meta.features[key])
        features[key] = {"dtype": ft["dtype"], "shape": tuple(ft["shape"]), "names": ft.get("names")}
    with atomic_dir(out, replace=True, create=False) as tmp:
        ds = LeRobotDataset.create(
            repo_id=f"{cfg.dataset.repo_id}_online", fps=ds_meta.fps, features=features,
            root=tmp, use_videos=any(ft["dtype"] == "video" for ft in features.values()),
        )
        task = getattr(cfg.env, "task_description", None) or str(cfg.env.task)
        for start, end in replay.episode_bounds[replay.n_expert_episodes:]:
            for i in range(start, end):
                frame = {"task": task}
                for key in replay.keys:
                    v = replay.column(key)[i]
                    frame[key] = v if key.startswith(IMAGE_PREFIX) or v.ndim else np.atleast_1d(v)
                    if features[key]["dtype"] == "float32":
                        frame[key] = np.asarray(frame[key], dtype=np.float32)
                ds.add_frame(frame)
            ds.save_episode()
        ds.finalize()
        if latent_meta is not None:
            write_latent_metadata(tmp, latent_meta)
    return out
