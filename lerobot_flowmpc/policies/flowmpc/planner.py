"""MPPI planning over FM proposals with a learned world model (paper section "Planning Objective").

``plan`` is a pure function: state (the warm-start mean) comes in and goes out explicitly, and all randomness
is drawn from the passed generator(s). Everything is batched over B environments.

Choices (documented here, as the paper leaves them open):
- Horizon: H actions a_0..a_{H-1} are planned (TD-MPC2's convention), scored by
  J = sum_{h<H} r_hat_h + Q(z_H, pi_BC(z_H)) (the paper's J, indexed so that H=1 plans one action).
- r_hat_h = sigmoid(reward logit): the reward is binary, so the sigmoid is its expected value.
- Q = mean over the online Q heads (TD-MPC2 plans with the average of two random heads; the mean of all heads
  is that average's expectation, without the noise).
- Samples: the K_pi proposals are fixed over the iterations (as TD-MPC2's policy trajectories); the other
  K - K_pi are redrawn each iteration from N(mean, std) and clamped to the action bounds [-1, 1].
- MPPI update: softmax(temperature * (J_elite - max J)) weights over the ``num_elites`` best samples;
  std clamped to [min_std, max_std].
- Initial sampling distribution: ``sampling_init="zero"`` (TD-MPC2) starts from the warm-start mean (zero
  at the new last step) with std = max_std; ``sampling_init="proposals"`` first applies one MPPI update to
  the FM proposals alone, so the Gaussian samples start at the FM policy's own mean and spread (a local
  refinement of the proposals; the warm start is then not used).
- ``rank_proposals`` (the policy's ``mode="rerank"``) scores whole FM chunks and returns the best one, for
  open-loop execution of its first actions like the FM policy's own chunking.
- Executed action: ``action_selection="sample_elite"`` (TD-MPC2 at evaluation) draws one elite with
  probability equal to its MPPI weight and executes its first action; ``"mean"`` executes the first action
  of the MPPI mean. The returned mean is always the MPPI mean; the caller passes it back next step and the
  planner shifts it by one step (warm start).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor

Generators = torch.Generator | Sequence[torch.Generator] | None


class PlannerWorldModel(Protocol):
    def encode(self, x: Tensor) -> Tensor: ...
    def next(self, z: Tensor, a: Tensor) -> Tensor: ...
    def reward(self, z: Tensor, a: Tensor) -> Tensor: ...
    def q(self, z: Tensor, a: Tensor) -> Tensor: ...
    def pi(self, z: Tensor) -> Tensor: ...


# First MPPI sampling distributions (see `PlannerConfig.sampling_init`).
SAMPLING_INITS = ("zero", "proposals")


@dataclass
class PlannerConfig:
    """The planner's settings (FlowMPCConfig carries the same field names)."""

    horizon: int = 3  # H, actions planned per step
    num_samples: int = 512  # K, trajectories per iteration (FM proposals included)
    iterations: int = 6  # MPPI iterations
    num_elites: int = 64  # elites used for the MPPI update
    temperature: float = 0.5  # MPPI weight temperature
    min_std: float = 0.05  # lower bound of the sampling std
    max_std: float = 2.0  # upper bound (and initial value) of the sampling std
    action_selection: str = "sample_elite"  # "sample_elite" (TD-MPC2 eval) or "mean"
    planning_discount: float = 1.0  # reward discount inside J (1.0: the paper's undiscounted sum)
    sampling_init: str = "zero"  # first sampling distribution: "zero" (TD-MPC2) or "proposals" (FM's)


def _randn(shape: tuple[int, ...], generator: Generators, like: Tensor) -> Tensor:
    """Standard normal (B, *shape) drawn from one generator or one generator per env."""
    if generator is None or isinstance(generator, torch.Generator):
        b = like.shape[0]
        return torch.randn((b, *shape), generator=generator, device=like.device, dtype=like.dtype)
    return torch.stack(
        [torch.randn(shape, generator=g, device=like.device, dtype=like.dtype) for g in generator]
    )  # (B, *shape)


def _categorical(probs: Tensor, generator: Generators) -> Tensor:
    """One index per row of probs (B, E) -> (B,)."""
    if generator is None or isinstance(generator, torch.Generator):
        return torch.multinomial(probs, 1, generator=generator).squeeze(1)
    return torch.cat(
        [torch.multinomial(p[None], 1, generator=g)[0] for p, g in zip(probs, generator, strict=True)]
    )


@torch.no_grad()
def evaluate_trajectories(world_model: PlannerWorldModel, z: Tensor, actions: Tensor, discount: float = 1.0):
    """J = sum_h r_hat_h + Q(z_H, pi_BC(z_H)) (paper eq. for J^(k)).

    z (B, K, Z), actions (B, K, H, A) -> (B, K).
    """
    value = torch.zeros(z.shape[:-1], device=z.device, dtype=z.dtype)  # (B, K)
    w = 1.0
    for h in range(actions.shape[2]):
        a = actions[:, :, h]  # (B, K, A)
        value = value + w * torch.sigmoid(world_model.reward(z, a))  # expected binary reward
        z = world_model.next(z, a)  # (B, K, Z)
        w *= discount
    a_term = world_model.pi(z)  # (B, K, A) in-distribution terminal action
    return value + w * world_model.q(z, a_term).mean(0)  # (B, K)


@torch.no_grad()
def rank_proposals(
    world_model: PlannerWorldModel, x: Tensor, proposals: Tensor, cfg: PlannerConfig
) -> tuple[Tensor, Tensor]:
    """Score whole FM chunks with J over their first H actions and pick the best one per env.

    x (B, Dx), proposals (B, K_pi, H_p >= H, A) -> (best chunk (B, H_p, A), J (B, K_pi)). The caller executes
    the chunk's first actions open-loop, as the FM policy itself does; choosing a chunk at random would be
    exactly the FM policy, so the world model only has to rank its own proposals.
    """
    b, k = proposals.shape[:2]
    z = world_model.encode(x).unsqueeze(1).expand(b, k, -1)  # (B, K_pi, Z)
    chunks = proposals.clamp(-1.0, 1.0)  # (B, K_pi, H_p, A)
    value = evaluate_trajectories(world_model, z, chunks[:, :, : cfg.horizon], cfg.planning_discount)
    # value: (B, K_pi)
    best = torch.nan_to_num(value, nan=-torch.inf).argmax(1)  # (B,)
    return chunks[torch.arange(b, device=x.device), best], value  # (B, H_p, A)


@torch.no_grad()
def plan(
    world_model: PlannerWorldModel,
    x: Tensor,
    proposals: Tensor | None,
    prev_mean: Tensor | None,
    cfg: PlannerConfig,
    generator: Generators = None,
    explore: bool = False,
) -> tuple[Tensor, Tensor]:
    """One MPPI planning step for B environments.

    x (B, Dx) model states; proposals (B, K_pi, H_p >= H, A) normalized FM action chunks or None;
    prev_mean (B, H, A) the previous step's returned mean or None. ``generator``: one generator or one
    per environment (then each env's result equals planning it alone with that generator).
    ``explore`` adds N(0, std_0^2) noise to the executed action (TD-MPC2 training-time exploration).
    Returns (action (B, A) in [-1, 1], new_mean (B, H, A)).
    """
    b, horizon = x.shape[0], cfg.horizon
    k_pi = 0 if proposals is None else proposals.shape[1]
    if k_pi > cfg.num_samples:
        raise ValueError(f"{k_pi} proposals exceed num_samples={cfg.num_samples}; lower num_fm_samples")
    if cfg.num_elites > cfg.num_samples:
        raise ValueError(f"num_elites={cfg.num_elites} exceeds num_samples={cfg.num_samples}")
    if cfg.sampling_init not in SAMPLING_INITS:
        raise ValueError(f"sampling_init must be 'zero' or 'proposals', got {cfg.sampling_init!r}")
    z = world_model.encode(x)  # (B, Z)
    a_dim = world_model.action_dim if hasattr(world_model, "action_dim") else proposals.shape[-1]
    z = z.unsqueeze(1).expand(b, cfg.num_samples, z.shape[-1])  # (B, K, Z)

    mean = torch.zeros(b, horizon, a_dim, device=x.device, dtype=x.dtype)  # (B, H, A)
    if prev_mean is not None:
        mean[:, :-1] = prev_mean[:, 1:]  # warm start: shift the previous mean by one step
    std = torch.full_like(mean, cfg.max_std)  # (B, H, A)
    fixed = None if proposals is None else proposals[:, :, :horizon].clamp(-1.0, 1.0)  # (B, K_pi, H, A)

    def mppi_update(actions: Tensor, value: Tensor, n_elites: int) -> tuple[Tensor, ...]:
        """Elites of (B, N, H, A) by value (B, N) -> (elite actions, weights, mean, std)."""
        value = torch.nan_to_num(value, nan=-torch.inf)
        elite_value, elite_idx = value.topk(n_elites, dim=1)  # (B, E)
        idx = elite_idx[:, :, None, None].expand(-1, -1, horizon, a_dim)  # (B, E, H, A)
        elites = torch.gather(actions, 1, idx)  # (B, E, H, A)
        score = torch.exp(cfg.temperature * (elite_value - elite_value[:, :1]))  # (B, E), max first
        score = score / score.sum(1, keepdim=True)
        new_mean = (score[:, :, None, None] * elites).sum(1)  # (B, H, A)
        var = (score[:, :, None, None] * (elites - new_mean.unsqueeze(1)).pow(2)).sum(1)  # (B, H, A)
        return elites, score, new_mean, var.sqrt().clamp(cfg.min_std, cfg.max_std)

    if cfg.sampling_init == "proposals" and fixed is not None:
        value = evaluate_trajectories(world_model, z[:, :k_pi], fixed, cfg.planning_discount)  # (B, K_pi)
        elite_actions, score, mean, std = mppi_update(fixed, value, min(cfg.num_elites, k_pi))
    n_gauss = cfg.num_samples - k_pi
    for _ in range(cfg.iterations):
        parts = [] if fixed is None else [fixed]
        if n_gauss > 0:
            eps = _randn((n_gauss, horizon, a_dim), generator, x)  # (B, K-K_pi, H, A)
            parts.append((mean.unsqueeze(1) + std.unsqueeze(1) * eps).clamp(-1.0, 1.0))
        actions = torch.cat(parts, 1)  # (B, K, H, A)
        value = evaluate_trajectories(world_model, z, actions, cfg.planning_discount)  # (B, K)
        elite_actions, score, mean, std = mppi_update(actions, value, cfg.num_elites)

    if cfg.action_selection == "sample_elite":
        pick = _categorical(score, generator)  # (B,)
        action = elite_actions[torch.arange(b, device=x.device), pick, 0]  # (B, A)
    elif cfg.action_selection == "mean":
        action = mean[:, 0]  # (B, A)
    else:
        raise ValueError(f"action_selection must be 'sample_elite' or 'mean', got {cfg.action_selection!r}")
    if explore:
        action = action + std[:, 0] * _randn((a_dim,), generator, x)
    return action.clamp(-1.0, 1.0), mean
