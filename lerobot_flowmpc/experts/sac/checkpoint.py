"""SAC checkpoint folders: write (atomically), read and validate, rebuild the agent from them.

Layout (written to a temporary folder, then renamed into place):
- ``model.safetensors``: actor, critics, target critics, ``log_alpha`` and observation statistics.
- ``training_state.safetensors``: optimizer moments, replay buffer contents, random generator state.
- ``sac.json``: the config, env dimensions/bounds and step counters.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from lerobot_flowmpc.atomic import atomic_dir

from .agent import SACAgent
from .buffer import TransitionBuffer
from .config import SACConfig, config_to_json

CHECKPOINT_FORMAT = "lerobot_flowmpc.sac/1"
MODEL_FILE = "model.safetensors"
TRAIN_STATE_FILE = "training_state.safetensors"
META_FILE = "sac.json"


def save_checkpoint(path: Path, agent: SACAgent, env_info: dict[str, Any], counters: dict[str, Any],
                    buffer: TransitionBuffer | None, generator: torch.Generator | None) -> None:
    """Write model + training state + json metadata into folder `path` atomically (an existing checkpoint
    there is replaced only once the new one is complete)."""
    with atomic_dir(path, replace=True) as tmp:
        model = {f"agent.{k}": v.detach().cpu().contiguous() for k, v in agent.state_dict().items()}
        save_file(model, str(tmp / MODEL_FILE))
        train = agent.optimizer_tensors()
        if buffer is not None:
            train.update(buffer.state_tensors())
        if generator is not None:
            train["generator_state"] = generator.get_state().cpu()
        save_file(train, str(tmp / TRAIN_STATE_FILE))
        meta = {"format": CHECKPOINT_FORMAT, "config": config_to_json(agent.cfg), "env": env_info,
                "counters": {**counters, "num_updates": agent.num_updates}}
        (tmp / META_FILE).write_text(json.dumps(meta, indent=2))


def read_checkpoint_meta(path: str | Path) -> tuple[Path, dict[str, Any]]:
    """Resolve a checkpoint folder (or a run folder holding `checkpoints/last`) and read its json."""
    p = Path(path)
    if (p / "checkpoints" / "last" / META_FILE).is_file():
        p = p / "checkpoints" / "last"
    if not p.exists():
        raise FileNotFoundError(f"SAC checkpoint {str(path)!r} does not exist; pass the folder written by "
                                "flowmpc-train-sac (its output_dir or output_dir/checkpoints/<step>)")
    for name in (META_FILE, MODEL_FILE):
        if not (p / name).is_file():
            raise FileNotFoundError(f"SAC checkpoint {str(p)!r} has no {name}; pass a folder written by "
                                    "flowmpc-train-sac")
    meta = json.loads((p / META_FILE).read_text())
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{str(p / META_FILE)!r} has format {meta.get('format')!r}, expected "
                         f"{CHECKPOINT_FORMAT!r}; it was not written by this SAC implementation")
    return p, meta


def build_agent(cfg: SACConfig, env_info: dict[str, Any], device: torch.device) -> SACAgent:
    """A fresh agent for `cfg` with the env dimensions and action bounds recorded in a checkpoint."""
    return SACAgent(cfg, env_info["obs_dim"], env_info["action_dim"], np.asarray(env_info["action_low"]),
                    np.asarray(env_info["action_high"])).to(device)


def load_model_weights(agent: SACAgent, ckpt_dir: Path) -> None:
    """Copy a checkpoint folder's model weights into `agent` (strict: every key must match)."""
    tensors = load_file(str(ckpt_dir / MODEL_FILE))
    state = {k.removeprefix("agent."): v for k, v in tensors.items()}
    agent.load_state_dict(state, strict=True)
