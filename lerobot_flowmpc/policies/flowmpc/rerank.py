"""Rerank mode: execute the FM chunk that a score ranks first (the policy's ``mode="rerank"``).

``rank_proposals`` scores whole FM chunks and returns the best one (or one of the ``top_k`` best, uniformly:
``rerank_top_k``), for open-loop execution of its first actions like the FM policy's own chunking. Scores:
``"j"``, the planner's J over the chunk's first actions (``planner.evaluate_trajectories``); ``"q"``, the Q
ensemble at the current state and the chunk's first action, no model rollout; ``"preference"``, a
preference among the FM's chunks fitted on branched rollouts, no world model (``chunk_preference.py``);
``"consensus"``, the chunks' geometric medoid (the chunk nearest the others), no world model. ``pool``
(``rerank_pool``) restricts the choice to the chunks most typical by consensus.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .chunk_preference import preference_scores
from .planner import (
    PlannerConfig,
    PlannerWorldModel,
    check_planner_config,
    ensemble_value,
    evaluate_trajectories,
    plan_length,
)

# rank_proposals: J over a model rollout, Q(x, a_0) at the current state, a fitted chunk preference, or the
# chunks' consensus (their medoid)
RERANK_SCORES = ("j", "q", "preference", "consensus")


def consensus_scores(chunks: Tensor) -> Tensor:
    """Minus each chunk's summed Euclidean distance to all K chunks of its env (itself at 0): the highest
    score is the proposals' geometric medoid, the FM's most typical draw (robust to a minority mode, which
    would pull the chunk nearest the mean toward it). A chunk with a NaN entry scores NaN and is left out of
    the others' sums, so it neither wins nor spoils the ranking.

    chunks (B, K, L, A) -> (B, K).
    """
    flat = chunks.flatten(2)  # (B, K, L*A)
    bad = flat.isnan().any(-1)  # (B, K)
    clean = flat.nan_to_num(0.0)  # (B, K, L*A)
    dist = torch.cdist(clean, clean, compute_mode="donot_use_mm_for_euclid_dist")  # (B, K, K), exact
    dist = dist.masked_fill(bad.unsqueeze(1), 0.0)  # a NaN chunk is no one's neighbour
    return (-dist.sum(2)).masked_fill(bad, float("nan"))  # (B, K)


@torch.no_grad()
def rank_proposals(
    world_model: PlannerWorldModel,
    x: Tensor,
    proposals: Tensor,
    cfg: PlannerConfig,
    top_k: int = 1,
    generator: torch.Generator | None = None,
    score: str = "j",
    preference: Tensor | None = None,
    pool: int = 0,
) -> tuple[Tensor, Tensor]:
    """Score whole FM chunks with J over their first ``plan_length(cfg)`` actions (``score="j"``), with the
    Q ensemble at the current state and each chunk's first action, no model rollout (``"q"``: Q_min(x, a_0)
    in the paper's value form), or with the learned chunk preference of weights ``preference`` (n, A)
    (``"preference"``, ``chunk_preference.preference_scores``), or by how close each chunk's first
    ``plan_length(cfg)`` actions lie to the other chunks' (``"consensus"``, ``consensus_scores``: the medoid
    ranks first); pick the best per env, or with ``top_k`` > 1 one of the ``top_k`` best, uniformly (drawn
    from ``generator``). With ``pool`` > 0 the choice is among the ``pool`` chunks that rank highest by
    consensus over the same actions (the FM's most typical draws); the scores returned are the chunks' own.

    x (B, Dx), proposals (B, K_pi, H_p >= L, A) -> (chosen chunk (B, H_p, A), every chunk's score (B, K_pi)).
    The caller executes the chunk's first actions open-loop, as the FM policy itself does; choosing a chunk at
    random would be exactly the FM policy (top_k = K_pi), so the world model only has to rank its own
    proposals.
    """
    check_planner_config(cfg)
    b, k = proposals.shape[:2]
    if not 1 <= top_k <= k or (top_k > 1 and generator is None):
        raise ValueError(f"top_k={top_k} with {k} proposals: need 1 <= top_k <= {k}, and a generator if > 1")
    if pool and not top_k <= pool <= k:
        raise ValueError(f"pool={pool}, top_k={top_k}, {k} proposals: need top_k <= pool <= {k} (0: off)")
    if score not in RERANK_SCORES:
        raise ValueError(f"score={score!r}: must be one of {RERANK_SCORES}")
    if score == "preference" and preference is None:
        raise ValueError("score='preference' needs preference= weights (benchmarks/fit_chunk_preference.py)")
    chunks = proposals.clamp(-1.0, 1.0)  # (B, K_pi, H_p, A)
    if score == "preference":
        value = preference_scores(chunks, preference)  # (B, K_pi)
    elif score == "consensus":
        value = consensus_scores(chunks[:, :, : plan_length(cfg)])  # (B, K_pi)
    else:
        z = world_model.encode(x).unsqueeze(1).expand(b, k, -1)  # (B, K_pi, Z)
        if score == "q":
            value = ensemble_value(world_model.q(z, chunks[:, :, 0]), cfg)  # (num_q, B, K_pi) -> (B, K_pi)
        else:
            value = evaluate_trajectories(world_model, z, chunks[:, :, : plan_length(cfg)], cfg)  # (B, K_pi)
    ranked = torch.nan_to_num(value, nan=-torch.inf)  # (B, K_pi)
    rows = torch.arange(b, device=x.device)
    if pool:
        scored = chunks[:, :, : plan_length(cfg)]  # (B, K_pi, L, A)
        typical = value if score == "consensus" else consensus_scores(scored)  # (B, K_pi), once
        kept = torch.nan_to_num(typical, nan=-torch.inf).topk(pool, dim=1).indices  # (B, pool)
        in_pool = torch.zeros_like(ranked, dtype=torch.bool).scatter_(1, kept, True)  # (B, K_pi)
        floor = torch.finfo(ranked.dtype).min  # a pool chunk scored NaN still ranks above every other chunk
        ranked = torch.where(in_pool, ranked.clamp_min(floor), -torch.inf)  # (B, K_pi)
    if top_k == 1:
        chosen = ranked.argmax(1)  # (B,)
    else:
        best = ranked.topk(top_k, dim=1).indices  # (B, top_k)
        chosen = best[rows, torch.randint(top_k, (b,), generator=generator, device=x.device)]  # (B,)
    return chunks[rows, chosen], value  # (B, H_p, A)
