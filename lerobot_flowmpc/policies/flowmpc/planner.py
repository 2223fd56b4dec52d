"""MPPI planning over FM proposals with a learned world model (paper section "Planning Objective").

``plan`` is a pure function: state (the warm-start mean) comes in and goes out explicitly, and all randomness
is drawn from the passed generator(s). Everything is batched over B environments.

Choices (documented here, as the paper leaves them open):
- Score (``value_form``): ``"paper"`` is the paper's J = sum_{h=0..H} r_hat_{t+h} + Q_min(x_{t+H+1},
  pi_BC(x_{t+H+1})): H+1 actions a_t..a_{t+H} are planned and Q is the minimum over the ensemble (the
  pessimistic estimate the TD targets use). ``"tdmpc2"`` is TD-MPC2's J = sum_{h<H} r_hat_h + mean_i
  Q_i(z_H, pi(z_H)) over H actions (the earlier form of this code).
- r_hat_h = sigmoid(reward logit): the reward is in [0, 1] (binary, the paper's, or ManiSkill's
  normalized_dense) and trained with BCE, so the sigmoid is its expected value.
- ``uncertainty_coef`` lambda subtracts lambda * std_i Q_i(x_{t+H+1}, pi_BC) (ensemble disagreement, as
  SAILOR's uncertainty cost and TD-M(PC)^2's remedy for overestimated out-of-distribution actions).
- ``state_clip`` clips predicted model states to [-c, c] at every step of the rollout, as the policy clips
  the real states the model was trained on (0: off).
- Samples: the K_pi proposals are fixed over the iterations (as TD-MPC2's policy trajectories). The other
  K - K_pi depend on ``sampling_init``: ``"zero"`` (TD-MPC2) draws them from N(mean, std) with the warm-start
  mean (zero at the new last step) and std = max_std; ``"proposals"`` first applies one MPPI update to the FM
  proposals alone, so the Gaussian starts at their weighted mean and spread; ``"residual"`` draws them as
  small residuals around the FM proposals (first iteration) and then around the previous iteration's
  elites, N(centre, residual_std^2), so every sample stays next to an FM chunk (SAILOR's residual around the
  base policy's plan). All samples are clamped to the action bounds [-1, 1].
- ``trust_radius`` r (a policy constraint, as SAILOR's clipped residual around the base policy's plan):
  proposals[:, 0] is the anchor, the chunk the FM policy itself would execute now (or another the policy
  chose: its ``anchor_choice``), and every candidate is clamped to [anchor - r, anchor + r]; r = 0 executes
  the anchor exactly, None turns the constraint off.
  ``trust_scale`` k makes the region the FM's own uncertainty: r = k * std over the proposals, per step and
  action coordinate (capped by ``trust_radius`` when both are set), so the planner may move where the FM
  proposals disagree and follows the FM where they agree (e.g. holding still at the goal).
  ``anchor_margin`` m gates the deviation (a conservative improvement step): the planner executes the
  anchor's action unless the sequence it would execute (the chosen elite, or the MPPI mean) scores at least
  m above the anchor's J; a NaN score keeps the anchor.
  ``hold_reward`` rho holds a success the FM already has: where the model predicts the anchor's own next
  action reaches reward r_hat(x_t, a_t^FM) >= rho, the anchor's action is executed whatever J says (at the
  goal every candidate earns r ~ 1, J differences are terminal-Q noise and "best" picks a moving one;
  PickCube's success also needs the arm at rest).
- MPPI update: softmax(temperature * (J_elite - max J)) weights over the ``num_elites`` best samples;
  std clamped to [min_std, max_std].
- ``rerank.rank_proposals`` (the policy's ``mode="rerank"``) scores whole FM chunks with this module's J (or
  Q, a fitted preference, or their consensus) and returns the best one, for open-loop execution like the
  FM's own chunking.
- Executed action: ``action_selection="sample_elite"`` (TD-MPC2 at evaluation) draws one elite with
  probability equal to its MPPI weight and executes its first action; ``"best"`` executes the first action of
  the highest-scoring sample; ``"mean"`` executes the first action of the MPPI mean. The returned mean is
  always the MPPI mean; the caller passes it back next step and the planner shifts it by one step (warm
  start).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor

Generators = torch.Generator | Sequence[torch.Generator]  # one for the batch, or one per env


class PlannerWorldModel(Protocol):
    def encode(self, x: Tensor) -> Tensor: ...
    def next(self, z: Tensor, a: Tensor) -> Tensor: ...
    def reward(self, z: Tensor, a: Tensor) -> Tensor: ...
    def q(self, z: Tensor, a: Tensor) -> Tensor: ...
    def pi(self, z: Tensor) -> Tensor: ...


# First MPPI sampling distributions (see `PlannerConfig.sampling_init`).
SAMPLING_INITS = ("zero", "proposals", "residual")
# Planning scores (see `PlannerConfig.value_form`).
VALUE_FORMS = ("paper", "tdmpc2")
# Executed actions (see `PlannerConfig.action_selection`).
ACTION_SELECTIONS = ("sample_elite", "best", "mean")


@dataclass
class PlannerConfig:
    """The planner's settings (FlowMPCConfig carries the same field names)."""

    horizon: int = 3  # H; the paper's J plans H+1 actions (H >= 0), TD-MPC2's H (H >= 1)
    num_samples: int = 512  # K, trajectories per iteration (FM proposals included)
    iterations: int = 6  # MPPI iterations
    num_elites: int = 64  # elites used for the MPPI update
    temperature: float = 0.5  # MPPI weight temperature
    min_std: float = 0.05  # lower bound of the sampling std
    max_std: float = 2.0  # upper bound (and initial value) of the sampling std
    action_selection: str = "sample_elite"  # "sample_elite" (TD-MPC2 eval), "best" or "mean"
    planning_discount: float = 1.0  # reward discount inside J (1.0: the paper's undiscounted sum)
    sampling_init: str = "zero"  # Gaussian samples: "zero" (TD-MPC2), "proposals" or "residual"
    value_form: str = "paper"  # "paper": H+1 rewards + min_i Q at x_{H+1}; "tdmpc2": H rewards + mean Q
    uncertainty_coef: float = 0.0  # lambda: J -= lambda * std over the Q heads at the terminal state
    residual_std: float = 0.1  # std of the residual samples around FM chunks (sampling_init="residual")
    state_clip: float = 0.0  # predicted model states clipped to [-c, c] in the rollout (0: off)
    trust_radius: float | None = None  # candidates within +-r of the anchor proposals[:, 0] (None: off)
    trust_scale: float | None = None  # region radius = k * std of the proposals (None: fixed trust_radius)
    # keep the anchor's action unless J beats the anchor's by m (None: off)
    anchor_margin: float | None = None
    # keep the anchor's action where its predicted reward >= this (None: off)
    hold_reward: float | None = None


def plan_length(cfg: PlannerConfig) -> int:
    """Actions per planned sequence: H+1 for the paper's J (sum over h = 0..H), H for TD-MPC2's."""
    return cfg.horizon + 1 if cfg.value_form == "paper" else cfg.horizon


def planner_rules(cfg) -> list[tuple[bool, tuple[str, ...], str]]:
    """(holds, fields it is about, what must hold) for every planner setting of ``cfg``: a PlannerConfig, or
    any config carrying its field names (FlowMPCConfig checks these with its own)."""
    return [
        (cfg.sampling_init in SAMPLING_INITS, ("sampling_init",), f"must be one of {SAMPLING_INITS}"),
        (cfg.value_form in VALUE_FORMS, ("value_form",), f"must be one of {VALUE_FORMS}"),
        (
            cfg.action_selection in ACTION_SELECTIONS,
            ("action_selection",),
            f"must be one of {ACTION_SELECTIONS}",
        ),
        (
            cfg.horizon >= (0 if cfg.value_form == "paper" else 1),
            ("horizon", "value_form"),
            "horizon must be >= 0 with value_form='paper' (H+1 actions planned), >= 1 with 'tdmpc2'",
        ),
        (cfg.num_samples >= 1 and cfg.iterations >= 1, ("num_samples", "iterations"), "must be >= 1"),
        (
            1 <= cfg.num_elites <= cfg.num_samples,
            ("num_elites", "num_samples"),
            "need 1 <= num_elites <= num_samples",
        ),
        (0.0 < cfg.min_std <= cfg.max_std, ("min_std", "max_std"), "need 0 < min_std <= max_std"),
        (cfg.temperature > 0.0, ("temperature",), "must be > 0"),
        (cfg.residual_std >= 0.0, ("residual_std",), "must be >= 0"),
        (cfg.uncertainty_coef >= 0.0, ("uncertainty_coef",), "must be >= 0"),
        (cfg.state_clip >= 0.0, ("state_clip",), "must be >= 0 (0 disables clipping)"),
        (
            cfg.trust_radius is None or cfg.trust_radius >= 0.0,
            ("trust_radius",),
            "must be >= 0 or null (off)",
        ),
        (cfg.trust_scale is None or cfg.trust_scale >= 0.0, ("trust_scale",), "must be >= 0 or null (off)"),
        (
            cfg.anchor_margin is None or cfg.anchor_margin >= 0.0,
            ("anchor_margin",),
            "must be >= 0 or null (off)",
        ),
        (
            cfg.hold_reward is None or 0.0 <= cfg.hold_reward <= 1.0,
            ("hold_reward",),
            "must be in [0, 1] or null (off)",
        ),
    ]


def check_planner_config(cfg: PlannerConfig) -> None:
    """Raise a one-line ValueError naming the bad planner setting and its value."""
    for holds, names, rule in planner_rules(cfg):
        if not holds:
            got = ", ".join(f"{n}={getattr(cfg, n)!r}" for n in names)
            raise ValueError(f"PlannerConfig: {got}: {rule}")


def _randn(shape: tuple[int, ...], generator: Generators, like: Tensor) -> Tensor:
    """Standard normal (B, *shape) drawn from one generator or one generator per env."""
    if isinstance(generator, torch.Generator):
        b = like.shape[0]
        return torch.randn((b, *shape), generator=generator, device=like.device, dtype=like.dtype)
    return torch.stack(
        [torch.randn(shape, generator=g, device=like.device, dtype=like.dtype) for g in generator]
    )  # (B, *shape)


def _categorical(probs: Tensor, generator: Generators) -> Tensor:
    """One index per row of probs (B, E) -> (B,)."""
    if isinstance(generator, torch.Generator):
        return torch.multinomial(probs, 1, generator=generator).squeeze(1)
    return torch.cat(
        [torch.multinomial(p[None], 1, generator=g)[0] for p, g in zip(probs, generator, strict=True)]
    )


@torch.no_grad()
def evaluate_trajectories(
    world_model: PlannerWorldModel, z: Tensor, actions: Tensor, cfg: PlannerConfig | None = None
) -> Tensor:
    """Score of each action sequence: sum_h r_hat_h over its L actions + the terminal Q term.

    Paper form (L = H+1): J = sum_{h=0..H} r_hat_{t+h} + min_i Q_i(x_{t+H+1}, pi_BC(x_{t+H+1})) (paper eq. for
    J^(k)); TD-MPC2 form: the mean over the heads. Minus ``uncertainty_coef`` * std_i Q_i when set.
    z (B, K, Z), actions (B, K, L, A) -> (B, K).
    """
    cfg = cfg or PlannerConfig()
    value = torch.zeros(z.shape[:-1], device=z.device, dtype=z.dtype)  # (B, K)
    w = 1.0
    for h in range(actions.shape[2]):
        a = actions[:, :, h]  # (B, K, A)
        value = value + w * torch.sigmoid(world_model.reward(z, a))  # expected reward in [0, 1]
        z = world_model.next(z, a)  # (B, K, Z)
        if cfg.state_clip > 0:
            z = z.clamp(-cfg.state_clip, cfg.state_clip)
        w *= cfg.planning_discount
    q = world_model.q(z, world_model.pi(z))  # (num_q, B, K) at the in-distribution terminal action
    return value + w * ensemble_value(q, cfg)  # (B, K)


def ensemble_value(q: Tensor, cfg: PlannerConfig) -> Tensor:
    """One value from the Q ensemble's heads q (num_q, ...) -> (...): their minimum (``value_form="paper"``)
    or mean (TD-MPC2), minus ``uncertainty_coef`` times their std (ensemble disagreement penalty)."""
    value = q.min(0).values if cfg.value_form == "paper" else q.mean(0)
    if cfg.uncertainty_coef > 0 and q.shape[0] > 1:
        value = value - cfg.uncertainty_coef * q.std(0)
    return value


@torch.no_grad()
def plan(
    world_model: PlannerWorldModel,
    x: Tensor,
    proposals: Tensor | None,
    prev_mean: Tensor | None,
    cfg: PlannerConfig,
    generator: Generators,
    explore: bool = False,
) -> tuple[Tensor, Tensor]:
    """One MPPI planning step for B environments.

    x (B, Dx) model states; proposals (B, K_pi, H_p >= L, A) normalized FM action chunks or None, with
    L = ``plan_length(cfg)``; prev_mean (B, L, A) the previous step's returned mean or None. ``generator``:
    one generator or one per environment (then each env's result equals planning it alone with that
    generator). ``explore`` adds N(0, std_0^2) noise to the executed action (TD-MPC2 training-time
    exploration; residual_std^2 with residual sampling).
    Returns (action (B, A) in [-1, 1], new_mean (B, L, A)).
    """
    check_planner_config(cfg)
    if generator is None:
        raise ValueError("plan draws its samples from the generator it is given, got None: pass "
                         "torch.Generator(device=x.device).manual_seed(seed), or one per environment")
    b, length = x.shape[0], plan_length(cfg)
    k_pi = 0 if proposals is None else proposals.shape[1]
    if k_pi > cfg.num_samples:
        raise ValueError(f"{k_pi} proposals exceed num_samples={cfg.num_samples}; lower num_fm_samples")
    if proposals is not None and proposals.shape[2] < length:
        raise ValueError(f"FM chunks of {proposals.shape[2]} actions are shorter than the {length} planned")
    residual = cfg.sampling_init == "residual" and k_pi > 0
    z = world_model.encode(x)  # (B, Z)
    a_dim = world_model.action_dim if hasattr(world_model, "action_dim") else proposals.shape[-1]
    z = z.unsqueeze(1).expand(b, cfg.num_samples, z.shape[-1])  # (B, K, Z)

    mean = torch.zeros(b, length, a_dim, device=x.device, dtype=x.dtype)  # (B, L, A)
    if prev_mean is not None and prev_mean.shape[1] == length:
        mean[:, :-1] = prev_mean[:, 1:]  # warm start: shift the previous mean by one step
    std = torch.full_like(mean, cfg.max_std)  # (B, L, A)
    fixed = None if proposals is None else proposals[:, :, :length].clamp(-1.0, 1.0)  # (B, K_pi, L, A)
    low, high = -1.0, 1.0  # action bounds, narrowed to the trust region around the anchor
    if (cfg.trust_radius is not None or cfg.trust_scale is not None) and fixed is not None:
        anchor = fixed[:, :1]  # (B, 1, L, A): the FM policy's own plan
        radius = torch.full_like(anchor, torch.inf if cfg.trust_radius is None else cfg.trust_radius)
        if cfg.trust_scale is not None:
            spread = fixed.std(1, keepdim=True) if k_pi > 1 else torch.zeros_like(anchor)  # (B, 1, L, A)
            radius = torch.minimum(radius, cfg.trust_scale * spread)
        low, high = (anchor - radius).clamp_min(-1.0), (anchor + radius).clamp_max(1.0)  # (B, 1, L, A)
        fixed = fixed.clamp(low, high)  # (B, K_pi, L, A)

    def mppi_update(actions: Tensor, value: Tensor, n_elites: int) -> tuple[Tensor, ...]:
        """Elites of (B, N, L, A) by value (B, N) -> (elite actions sorted best first, their J, weights,
        mean, std)."""
        value = torch.nan_to_num(value, nan=-torch.inf)
        elite_value, elite_idx = value.topk(n_elites, dim=1)  # (B, E), best first
        idx = elite_idx[:, :, None, None].expand(-1, -1, length, a_dim)  # (B, E, L, A)
        elites = torch.gather(actions, 1, idx)  # (B, E, L, A)
        score = torch.exp(cfg.temperature * (elite_value - elite_value[:, :1]))  # (B, E), max first
        score = score / score.sum(1, keepdim=True)
        new_mean = (score[:, :, None, None] * elites).sum(1)  # (B, L, A)
        var = (score[:, :, None, None] * (elites - new_mean.unsqueeze(1)).pow(2)).sum(1)  # (B, L, A)
        return elites, elite_value, score, new_mean, var.sqrt().clamp(cfg.min_std, cfg.max_std)

    if cfg.sampling_init == "proposals" and fixed is not None:
        value = evaluate_trajectories(world_model, z[:, :k_pi], fixed, cfg)  # (B, K_pi)
        elite_actions, elite_value, score, mean, std = mppi_update(fixed, value, min(cfg.num_elites, k_pi))
    centres = fixed  # residual sampling: around the FM chunks first, then around the elites
    n_gauss = cfg.num_samples - k_pi
    for _ in range(cfg.iterations):
        parts = [] if fixed is None else [fixed]
        if n_gauss > 0:
            eps = _randn((n_gauss, length, a_dim), generator, x)  # (B, K-K_pi, L, A)
            if residual:
                pick = torch.arange(n_gauss, device=x.device) % centres.shape[1]  # cycle over the centres
                gauss = centres[:, pick] + cfg.residual_std * eps  # (B, K-K_pi, L, A)
            else:
                gauss = mean.unsqueeze(1) + std.unsqueeze(1) * eps  # (B, K-K_pi, L, A)
            parts.append(gauss.clamp(low, high))  # action bounds or the trust region
        actions = torch.cat(parts, 1)  # (B, K, L, A)
        value = evaluate_trajectories(world_model, z, actions, cfg)  # (B, K)
        elite_actions, elite_value, score, mean, std = mppi_update(actions, value, cfg.num_elites)
        centres = elite_actions

    anchor_value = value[:, 0] if fixed is not None else None  # (B,) J of the FM's own plan
    rows = torch.arange(b, device=x.device)
    gated = cfg.anchor_margin is not None and anchor_value is not None
    if cfg.action_selection == "sample_elite":
        pick = _categorical(score, generator)  # (B,)
        action, chosen_value = elite_actions[rows, pick, 0], elite_value[rows, pick]  # (B, A), (B,)
    elif cfg.action_selection == "best":
        # the highest J of the last iteration
        action, chosen_value = elite_actions[:, 0, 0], elite_value[:, 0]
    else:
        action = mean[:, 0]  # (B, A)
        chosen_value = (evaluate_trajectories(world_model, z[:, :1], mean[:, None], cfg)[:, 0] if gated
                        else None)
    if gated:
        # Deviate only for a clear predicted gain of the executed sequence; NaN keeps the FM's action.
        deviate = (chosen_value - anchor_value) >= cfg.anchor_margin  # (B,)
        action = torch.where(deviate[:, None], action, fixed[:, 0, 0])  # (B, A)
    if cfg.hold_reward is not None and fixed is not None:
        r_fm = torch.sigmoid(world_model.reward(z[:, :1], fixed[:, :1, 0]))[:, 0]  # (B,) r_hat(x_t, a_t^FM)
        # (B, A); NaN: no hold
        action = torch.where((r_fm >= cfg.hold_reward)[:, None], fixed[:, 0, 0], action)
    if explore:
        noise_std = torch.full_like(std[:, 0], cfg.residual_std) if residual else std[:, 0]  # (B, A)
        action = action + noise_std * _randn((a_dim,), generator, x)
    if torch.is_tensor(low):
        action = action.clamp(low[:, 0, 0], high[:, 0, 0])  # (B, A): exploration stays in the region
    return action.clamp(-1.0, 1.0), mean
