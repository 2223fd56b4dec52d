"""A trained SAC actor as a privileged-state demonstrator (the interface the data collector drives)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from .agent import SACAgent
from .checkpoint import build_agent, load_model_weights, read_checkpoint_meta
from .config import config_from_json


class SACExpert:
    """A trained SAC actor as a privileged-state expert: deterministic mean action tanh(mu(s))."""

    def __init__(self, agent: SACAgent, env_info: dict[str, Any], counters: dict[str, Any]):
        self.agent = agent.eval()
        self.env_info = env_info
        self.counters = counters
        self.device = next(agent.parameters()).device

    @classmethod
    def load(cls, path: str | Path, device: str | torch.device = "cpu") -> SACExpert:
        """Load from a checkpoint folder or a run folder (uses its `checkpoints/last`)."""
        ckpt_dir, meta = read_checkpoint_meta(path)
        cfg = config_from_json(meta["config"])
        agent = build_agent(cfg, meta["env"], torch.device(device))
        load_model_weights(agent, ckpt_dir)
        return cls(agent, meta["env"], meta["counters"])

    @property
    def env_id(self) -> str:
        return self.env_info["env_id"]

    @property
    def control_mode(self) -> str:
        return self.env_info["control_mode"]

    @property
    def obs_dim(self) -> int:
        return int(self.env_info["obs_dim"])

    @property
    def action_dim(self) -> int:
        return int(self.env_info["action_dim"])

    def check_env(self, env_id: str, control_mode: str) -> None:
        """Raise ValueError unless this expert was trained on `env_id` with `control_mode`."""
        if (env_id, control_mode) != (self.env_id, self.control_mode):
            raise ValueError(f"SAC expert was trained on {self.env_id} with "
                             f"control_mode={self.control_mode}, not {env_id} with "
                             f"control_mode={control_mode}; use a matching env or checkpoint")

    def reset(self, env_ids: np.ndarray | list[int] | None = None) -> None:
        """No per-episode state (the policy is Markov in the privileged state); `env_ids` is accepted for
        interface parity with the scripted expert."""

    def act(self, environment_state: np.ndarray) -> np.ndarray:
        """environment_state (N, D_priv) ManiSkill flat state -> actions (N, A) float32 within bounds."""
        x = np.asarray(environment_state, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.obs_dim:
            raise ValueError(f"environment_state must have shape (N, {self.obs_dim}) for {self.env_id}, "
                             f"got {x.shape}; pass ManiSkill's flat obs_mode='state' vector")
        with torch.no_grad():
            a = self.agent.act(torch.from_numpy(x).to(self.device), deterministic=True)
        return a.cpu().numpy().astype(np.float32)
