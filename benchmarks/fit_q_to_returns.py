"""Refit a FlowMPC world model's Q heads to the Monte Carlo returns of its own replay's episodes, so that Q
is the value of the behaviour that produced the data (the expert's demonstrations, the planner's online
episodes) instead of TD training's value of the pi_BC head; write the result as a new checkpoint.

TD training (paper, "Training Objectives") regresses Q_i(x_t, a_t) on r_t + gamma * min_j Q_j^target(x_{t+1},
pi_BC(x_{t+1})): the value of acting with pi_BC from x_{t+1} on. The planner executes one action and then the
FM (through the planner) acts again, so the value it needs is the FM's. Here, on the replay's frames, every
head is regressed on

    G_t = sum_{k >= 0} gamma^k r_{t+k}   (to the episode's last frame; gamma from the checkpoint)

by MSE, Adam on the Q heads alone (everything else frozen), and the target heads are set to the refitted
ones. The returns stop at each episode's end (the time limit counts as terminal, where TD training
bootstraps through it), so Q is lowered on an episode's last ~1/(1 - gamma) frames, after the grasp where the
trust region leaves the planner almost no room; early frames, where it has room, keep their full returns.
Every ``held_out_every``-th episode is left out of the fit and scored before and after (MSE, and how well
Q_min at an online episode's first frame tells its end success apart: AUC):

    python benchmarks/fit_q_to_returns.py \\
        --policy_path=<run>/flowmpc_online/checkpoints/last/pretrained_model --output_dir=outputs/q_on_returns
    flowmpc-eval ... --policy.path=outputs/q_on_returns   (the planner with the checkpoint's own flags)
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.constants import ACTION, OBS_STATE, REWARD, SUCCESS

from lerobot_flowmpc import compat
from lerobot_flowmpc.cli_config import parse_cli
from lerobot_flowmpc.eval.metrics import auc
from lerobot_flowmpc.online.replay import ReplayBuffer
from lerobot_flowmpc.paths import check_new_output_dir
from lerobot_flowmpc.policies.flowmpc.latent_cache import FM_LATENT
from lerobot_flowmpc.policies.flowmpc.modeling_flowmpc import FlowMPCPolicy

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fit_chunk_preference import flowmpc_config, write_fitted_policy  # noqa: E402

FIT_RECORD = "returns_fit.json"  # in a refitted checkpoint: the options it was fitted with


@dataclass
class FitQReturnsConfig:
    # The FlowMPC checkpoint: the pretrained_model folder of an online run (flowmpc-train-online).
    policy_path: str = ""
    # The replay folder (replay.npz + replay.json); null: <policy_path>/../training_state, the online run's.
    replay_dir: Path | None = None
    # Adam steps on minibatches of frames.
    steps: int = 2000
    # Adam learning rate.
    lr: float = 3e-4
    # Frames per step.
    batch_size: int = 256
    # Every n-th episode (n-1, 2n-1, ...) is left out of the fit and scored (0: none).
    held_out_every: int = 10
    # Seed of the minibatch draws.
    seed: int = 0
    # Where the refitted checkpoint goes (a new folder); null: fit and score only.
    output_dir: Path | None = None

    @compat.reports_errors
    def __post_init__(self) -> None:
        if not self.policy_path:
            raise ValueError("policy_path is empty: pass --policy_path=<run>/checkpoints/last/"
                             "pretrained_model")
        if self.steps < 1 or self.lr <= 0 or self.batch_size < 1 or self.held_out_every < 0:
            raise ValueError(f"steps={self.steps}, lr={self.lr}, batch_size={self.batch_size}, "
                             f"held_out_every={self.held_out_every}: need steps >= 1, lr > 0, batch_size "
                             ">= 1 and held_out_every >= 0; fix --steps / --lr / --batch_size / "
                             "--held_out_every")
        if self.held_out_every == 1:
            raise ValueError("held_out_every=1 holds every episode out of the fit: pass 0 (none) or 2 or "
                             "more; fix --held_out_every")


def discounted_returns(reward: np.ndarray, bounds: list[tuple[int, int]], gamma: float) -> np.ndarray:
    """G_t = r_t + gamma * G_{t+1} within each ``[start, end)`` episode, G = 0 after its last frame:
    rewards (N,) -> returns (N,) float32."""
    returns = np.zeros(len(reward), dtype=np.float64)
    for start, end in bounds:
        g = 0.0
        for t in range(end - 1, start - 1, -1):
            g = float(reward[t]) + gamma * g
            returns[t] = g
    return returns.astype(np.float32)


def replay_inputs(flowmpc: FlowMPCPolicy, preprocessor, replay: ReplayBuffer) -> tuple[Tensor, Tensor]:
    """Every replay frame as the world model sees it in training: normalized x = [s, z_viz] (N, Dx) and
    action (N, A)."""
    keys = [OBS_STATE, ACTION, *([FM_LATENT] if FM_LATENT in replay.keys else [])]
    batch = preprocessor({k: torch.from_numpy(replay.column(k)) for k in keys})
    return flowmpc.model_states(batch)[:, 0], batch[ACTION]  # (N, 1, Dx) -> (N, Dx); (N, A)


def fit_q_to_returns(flowmpc: FlowMPCPolicy, x: Tensor, action: Tensor, returns: Tensor, steps: int,
                     lr: float, batch_size: int, generator: torch.Generator) -> None:
    """Regress every Q head on ``returns`` at (x, action) in place ((N, Dx), (N, A), (N,)); targets synced."""
    wm = flowmpc.world_model
    with torch.no_grad():
        z = wm.encode(x)  # (N, Z)
    opt = torch.optim.Adam(wm.q_parameters(), lr=lr)
    for _ in tqdm(range(steps), desc="Q on returns", leave=False):
        idx = torch.randint(len(returns), (batch_size,), generator=generator)
        loss = (wm.q(z[idx], action[idx]) - returns[idx]).pow(2).mean()  # (num_q, B) against (B,)
        opt.zero_grad()
        loss.backward()
        opt.step()
    wm.sync_q_targets()


@torch.no_grad()
def q_min_and_mse(flowmpc: FlowMPCPolicy, x: Tensor, action: Tensor, returns: Tensor) -> tuple[Tensor, float]:
    """Q_min(x, a) over the heads (N,), and the heads' MSE against ``returns`` (N,)."""
    wm = flowmpc.world_model
    q = wm.q(wm.encode(x), action)  # (num_q, N)
    return q.min(0).values, float((q - returns).pow(2).mean())


def main(argv: list[str] | None = None) -> dict[str, float]:
    cfg = parse_cli(FitQReturnsConfig, argv)
    if cfg.output_dir is not None:
        check_new_output_dir(cfg.output_dir)
    flowmpc_config(cfg.policy_path)  # a FlowMPC checkpoint
    replay_dir = cfg.replay_dir or Path(cfg.policy_path).parent / "training_state"
    try:
        replay = ReplayBuffer.load(replay_dir)
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(f"{e}: pass --replay_dir=<the online run's checkpoints/last/training_state>"
                         ) from None
    flowmpc = FlowMPCPolicy.from_pretrained(cfg.policy_path)
    preprocessor, _ = make_pre_post_processors(policy_cfg=flowmpc.config, pretrained_path=cfg.policy_path)
    missing = [k for k in (OBS_STATE, ACTION, REWARD, SUCCESS) if k not in replay.keys]
    if missing:
        raise SystemExit(f"the replay in {replay_dir} lacks {missing}: pass the replay of a "
                         "flowmpc-train-online run on a dataset recorded with next.success (flowmpc-collect "
                         "records it)")
    if replay.n_expert_episodes == len(replay.episode_bounds):
        raise SystemExit(f"the replay in {replay_dir} holds no online episode, so no return of the planner's "
                         "own: pass the replay of a flowmpc-train-online run")
    widths = (replay.column(OBS_STATE).shape[-1],
              replay.column(FM_LATENT).shape[-1] if FM_LATENT in replay.keys else 0)  # (Ds, viz_dim)
    if sum(widths) != flowmpc.x_dim or widths[1] != flowmpc.viz_dim:
        wanted = (flowmpc.x_dim - flowmpc.viz_dim, flowmpc.viz_dim)
        raise SystemExit(f"the replay's state and FM latent have widths {widths}, the world model of "
                         f"{cfg.policy_path} takes {wanted}: pass the replay of that checkpoint's run")
    x, action = replay_inputs(flowmpc, preprocessor, replay)
    returns_np = discounted_returns(replay.column(REWARD), replay.episode_bounds, flowmpc.config.gamma)
    returns = torch.from_numpy(returns_np).to(x.device)

    n_ep = len(replay.episode_bounds)
    held = {e for e in range(n_ep) if cfg.held_out_every and e % cfg.held_out_every == cfg.held_out_every - 1}
    frames = [np.arange(*replay.episode_bounds[e]) for e in range(n_ep)]
    fit_idx = torch.from_numpy(np.concatenate([frames[e] for e in range(n_ep) if e not in held]))
    held_idx = torch.from_numpy(np.concatenate([frames[e] for e in sorted(held)])) if held else fit_idx
    online = [e for e in sorted(held) if e >= replay.n_expert_episodes] or list(
        range(replay.n_expert_episodes, n_ep))  # held-out online episodes, else all of them
    first = torch.tensor([replay.episode_bounds[e][0] for e in online])
    success = torch.tensor([bool(replay.column(SUCCESS)[replay.episode_bounds[e][1] - 1]) for e in online])

    def scores() -> tuple[float, float]:  # MSE on the held-out frames, AUC at the scored first frames
        q_min, _ = q_min_and_mse(flowmpc, x[first], action[first], returns[first])
        mse = q_min_and_mse(flowmpc, x[held_idx], action[held_idx], returns[held_idx])[1]
        return mse, auc(q_min.cpu().numpy(), success.numpy())

    mse_before, auc_before = scores()
    gen = torch.Generator().manual_seed(cfg.seed)
    fit_q_to_returns(flowmpc, x[fit_idx], action[fit_idx], returns[fit_idx], cfg.steps, cfg.lr,
                     cfg.batch_size, gen)
    mse_after, auc_after = scores()
    figures = {"mse_held_out_before": mse_before, "mse_held_out_after": mse_after,
               "auc_first_frame_before": auc_before, "auc_first_frame_after": auc_after}
    print(f"{len(replay)} frames in {n_ep} episodes ({replay.n_expert_episodes} demonstrations), returns in "
          f"[{returns_np.min():.2f}, {returns_np.max():.2f}]; {len(held)} episodes held out, "
          f"{len(online)} online episodes scored ({int(success.sum())} successful)")
    scored = "held-out" if any(e >= replay.n_expert_episodes for e in held) else "fitted (none held out)"
    print(f"| Q heads | MSE to G_t, {'held-out' if held else 'fitted (none held out)'} frames | AUC of Q_min "
          f"at the first frame for end success, {scored} online episodes |")
    print("| --- | ---: | ---: |")
    print(f"| TD (the checkpoint's) | {mse_before:.3f} | {auc_before:.3f} |")
    print(f"| refitted to G_t ({cfg.steps} steps) | {mse_after:.3f} | {auc_after:.3f} |")
    if cfg.output_dir is not None:
        write_fitted_policy(cfg, flowmpc, FIT_RECORD)  # the refitted Q heads in a copy of the checkpoint
        print(f"wrote {cfg.output_dir}")
    return figures


if __name__ == "__main__":
    main()
