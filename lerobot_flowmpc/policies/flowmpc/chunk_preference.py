"""A learned preference among the FM's own chunks, fitted on branched rollouts (not part of the paper).

At one state the FM proposes K chunks; ``benchmarks/chunk_ranking.py`` executes each in its own copy of the
env and records which end in success. The preference is a conditional logit over those K chunks (a softmax
over the chunks of one state, as in discrete-choice models): a chunk's score is a linear function of how it
departs from the proposals' mean, per step and action coordinate, in units of the proposals' spread there:

    d_k = (c_k[:n] - mean_j c_j[:n]) / (std_j c_j[:n] + eps),    score_k = <w, d_k>,    w: (n, A)

It reads neither the state nor the world model: it learns in which directions the FM's own samples that
succeed tend to lie, relative to the rest, wherever the FM is. Subtracting the mean changes no ranking (the
softmax and the argmax are shift-invariant), it only centres the scores; the std makes them scale-free.
``rank_proposals(..., score="preference")`` (rerank mode, ``--policy.rerank_score=preference``) executes the
chunk it scores best.
"""

from __future__ import annotations

import torch
from torch import Tensor

EPS = 1e-3  # added to the proposals' std: coordinates the proposals agree on do not divide by ~0


def chunk_deviations(chunks: Tensor, n: int) -> Tensor:
    """Each chunk's first ``n`` actions, bounded to [-1, 1] as they are executed, as deviations from the
    chunks' mean, divided by their std (over the K chunks of one state): chunks (B, K, H >= n, A) ->
    (B, K, n, A)."""
    if not 1 <= n <= chunks.shape[2]:
        raise ValueError(f"the preference reads {n} actions of chunks of {chunks.shape[2]}: fit it with "
                         f"--steps <= {chunks.shape[2]}")
    head = chunks[:, :, :n].clamp(-1.0, 1.0)  # (B, K, n, A)
    std = head.std(1, keepdim=True, correction=int(head.shape[1] > 1))  # (B, 1, n, A); one chunk: 0
    return (head - head.mean(1, keepdim=True)) / (std + EPS)


def preference_scores(chunks: Tensor, weights: Tensor) -> Tensor:
    """The preference's score of every chunk: chunks (B, K, H, A), weights (n, A) -> (B, K)."""
    if weights.shape[-1] != chunks.shape[-1]:
        raise ValueError(f"preference weights for {weights.shape[-1]}-D actions, chunks of "
                         f"{chunks.shape[-1]}-D ones: fit it again for this FM")
    dev = chunk_deviations(chunks, weights.shape[0])  # (B, K, n, A)
    return (dev * weights.to(dev)).sum((-1, -2))  # (B, K)


def fit_preference(chunks: Tensor, end: Tensor, n: int, l2: float = 1e-3, max_iter: int = 200) -> Tensor:
    """Fit the weights (n, A) by maximum likelihood of the conditional logit with an L2 penalty ``l2``:
    for each branch point, the softmax of the K scores against its successes spread evenly (points whose
    chunks all succeed or all fail carry no information and are left out). chunks (P, K, H, A), end (P, K)
    bool. Deterministic (L-BFGS from zero; with l2 > 0 the loss is strictly convex)."""
    if l2 <= 0:
        raise ValueError(f"l2={l2}: must be > 0 (without it separable points have no finite optimum)")
    y = end.to(torch.float64)  # (P, K)
    mixed = (y.sum(1) > 0) & (y.sum(1) < y.shape[1])  # (P,)
    if not mixed.any():
        raise ValueError("no branch point has both a successful and a failed chunk: nothing to fit the "
                         "preference on; branch more seeds (benchmarks/chunk_ranking.py)")
    dev = chunk_deviations(chunks[mixed].to(torch.float64), n).flatten(2)  # (P', K, n*A)
    target = y[mixed] / y[mixed].sum(1, keepdim=True)  # (P', K): the successes, evenly
    w = torch.zeros(dev.shape[-1], dtype=torch.float64, device=dev.device, requires_grad=True)
    opt = torch.optim.LBFGS([w], max_iter=max_iter, line_search_fn="strong_wolfe")

    def closure() -> Tensor:
        opt.zero_grad()
        loss = -(target * (dev @ w).log_softmax(1)).sum(1).mean() + l2 * w.pow(2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    return w.detach().view(n, -1).to(torch.float32)  # (n, A)
