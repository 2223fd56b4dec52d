"""Does a FlowMPC world model's value tell the episodes that will succeed from those that will fail? Measured
on episodes it never trained on, no rollouts.

``flowmpc-train-online`` saves its replay (the expert frames, then every episode the planner collected) in
each checkpoint's ``training_state``. A checkpoint saved earlier in the same run never trained on the episodes
collected after it, so scoring those is an out-of-sample test. For each step t of those episodes this prints
how well V(x_t) = min_i Q_i(x_t, pi_BC(x_t)) (the planner's terminal value) and min_i Q_i(x_t, a_t) separate
the episodes that end in success from those that fail: the AUC (the chance that a succeeding episode's value
is above a failing one's; 0.5 is chance, 1 perfect) and the mean value of each group.

    python benchmarks/value_discrimination.py \\
        --policy_path=outputs/bench_rgb/flowmpc_online/checkpoints/004000/pretrained_model \\
        --replay=outputs/bench_rgb/flowmpc_online/checkpoints/008000/training_state

``--first_episode`` defaults to the first episode collected after ``--policy_path``'s checkpoint (read from
its ``training_state/online_state.json``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from lerobot.utils.constants import SUCCESS

from lerobot_flowmpc import compat
from lerobot_flowmpc.cli_config import parse_cli
from lerobot_flowmpc.eval.metrics import auc


@dataclass
class ValueDiscriminationConfig:
    # The FlowMPC checkpoint to score with (a pretrained_model folder of an online run).
    policy_path: str = ""
    # A later checkpoint's training_state folder of the same run (it holds replay.npz).
    replay: str = ""
    # First replay episode scored (default: the first one collected after --policy_path's checkpoint).
    first_episode: int | None = None
    # Episode steps t at which the values are compared.
    steps: list[int] = field(default_factory=lambda: [0, 5, 10, 15, 20, 30])

    @compat.reports_errors
    def __post_init__(self) -> None:
        if not self.policy_path or not self.replay:
            raise ValueError("pass --policy_path=<FlowMPC checkpoint> and --replay=<later training_state>")
        if any(t < 0 for t in self.steps):
            raise ValueError(f"steps must be >= 0, got {self.steps}; fix --steps")


def frames_at(bounds: np.ndarray, t: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows and frame indices of frame t of the episodes [start, end) in bounds (E, 2) longer than t."""
    rows = np.flatnonzero(bounds[:, 1] - bounds[:, 0] > t)  # (E',)
    return rows, bounds[rows, 0] + t


@torch.no_grad()
def values(world_model, x: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
    """(min_i Q_i(z, pi_BC(z)), min_i Q_i(z, a)), z = encode(x); x (N, Dx), action (N, A) -> (N,), (N,)."""
    z = world_model.encode(x)  # (N, Z)
    return world_model.q(z, world_model.pi(z)).min(0).values, world_model.q(z, action).min(0).values


def default_first_episode(policy_path: str, n_expert_episodes: int) -> int:
    """The first replay episode collected after the checkpoint at ``policy_path`` (its online_state.json)."""
    state = Path(policy_path).parent / "training_state" / "online_state.json"
    if not state.is_file():
        raise SystemExit(f"{state} not found: --policy_path is no online checkpoint; pass --first_episode")
    return n_expert_episodes + int(json.loads(state.read_text())["episodes"])


@torch.no_grad()
def score_replay(policy, preprocessor, replay, first_episode: int, steps: list[int]) -> list[dict]:
    """One row per step t: episodes scored, how many end in success, each group's mean V, AUC of V and of
    Q(x_t, a_t). ``replay`` a ReplayBuffer; its observation columns are raw, as the preprocessor expects."""
    from lerobot.utils.constants import ACTION, OBS_STATE

    from lerobot_flowmpc.policies.flowmpc.latent_cache import FM_LATENT

    if policy.viz_dim > 0 and FM_LATENT not in replay.keys:
        raise SystemExit(f"the replay has no {FM_LATENT} column, the policy's FM has a camera: use a FlowMPC "
                         "online run's replay (it caches the FM latent of every frame)")
    bounds = np.asarray(replay.episode_bounds, dtype=np.int64)[first_episode:]  # (E, 2)
    if len(bounds) == 0:
        raise SystemExit(f"the replay has no episode from {first_episode} on: pass a later --replay")
    label = replay.column(SUCCESS)[bounds[:, 1] - 1].astype(bool)  # (E,) success at the last frame
    keys = [k for k in (OBS_STATE, FM_LATENT) if k in replay.keys]
    out = []
    for t in steps:
        rows, idx = frames_at(bounds, t)
        if len(rows) == 0:
            continue
        batch = preprocessor({k: torch.from_numpy(replay.column(k)[idx]) for k in [*keys, ACTION]})
        x = policy.model_states(batch)[:, 0]  # (N, 1, Dx) -> (N, Dx)
        v, qa = (a.numpy() for a in values(policy.world_model, x, batch[ACTION]))
        lab = label[rows]
        out.append({"t": t, "episodes": len(rows), "successes": int(lab.sum()),
                    "v_success": float(v[lab].mean()) if lab.any() else float("nan"),
                    "v_fail": float(v[~lab].mean()) if (~lab).any() else float("nan"),
                    "auc_v": auc(v, lab), "auc_qa": auc(qa, lab)})
    return out


def main(argv: list[str] | None = None) -> list[dict]:
    from lerobot.policies import make_pre_post_processors

    from lerobot_flowmpc.online.replay import ReplayBuffer
    from lerobot_flowmpc.policies.flowmpc.modeling_flowmpc import FlowMPCPolicy

    cfg = parse_cli(ValueDiscriminationConfig, argv)
    replay = ReplayBuffer.load(Path(cfg.replay))
    first = cfg.first_episode
    if first is None:
        first = default_first_episode(cfg.policy_path, replay.n_expert_episodes)
    policy = FlowMPCPolicy.from_pretrained(cfg.policy_path).eval()
    preprocessor, _ = make_pre_post_processors(policy.config, pretrained_path=cfg.policy_path)
    rows = score_replay(policy, preprocessor, replay, first, cfg.steps)
    print(f"{cfg.policy_path} on replay episodes {first}+ of {cfg.replay}")
    print("| step t | episodes | end in success | mean V, success | mean V, fail | AUC of V | "
          "AUC of Q(x_t, a_t) |")
    print("| ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        print(f"| {r['t']} | {r['episodes']} | {r['successes']} | {r['v_success']:.2f} | {r['v_fail']:.2f} | "
              f"{r['auc_v']:.2f} | {r['auc_qa']:.2f} |")
    return rows


if __name__ == "__main__":
    main()
