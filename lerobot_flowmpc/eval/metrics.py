"""The paper's success metrics with 95% confidence intervals.

- anytime success: the episode reached ``success`` at any step (ManiSkill's ``success_once``);
- end success: ``success`` holds at the episode's last step (ManiSkill's ``success_at_end``).

Confidence intervals are Wilson score intervals (Wilson, 1927). We use Wilson rather than the normal
(Wald) interval because success rates here sit near 0 or 1 (the paper reports 93-99%), where the Wald
interval collapses to zero width and leaves [0, 1]; Wilson stays inside [0, 1], has non-zero width at
k = 0 and k = n, and its coverage is close to nominal without Clopper-Pearson's over-conservatism.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from statistics import NormalDist

import numpy as np
import torch

CONFIDENCE = 0.95


@dataclass(frozen=True)
class EpisodeResult:
    """Outcome of one evaluation episode."""

    seed: int | None  # env seed of the episode (None when unseeded)
    anytime: bool  # success at any step of the episode
    end: bool  # success at the episode's last step
    sum_reward: float  # undiscounted return
    length: int  # number of env steps taken (up to and including the first done)


def wilson_interval(successes: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion ``successes / n``.

    The bounds are the two roots p of ``(p_hat - p)^2 = z^2 p (1 - p) / n``.
    """
    if n <= 0:
        raise ValueError(f"wilson_interval needs n >= 1 episodes, got n={n}")
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in [0, n={n}], got {successes}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    z = NormalDist().inv_cdf(0.5 + confidence / 2.0)
    p_hat = successes / n
    denom = 1.0 + z * z / n
    center = (p_hat + z * z / (2.0 * n)) / denom
    half = z / denom * math.sqrt(p_hat * (1.0 - p_hat) / n + z * z / (4.0 * n * n))
    # At k = 0 (k = n) the lower (upper) root is exactly 0 (1); set it so round-off cannot move it.
    low = 0.0 if successes == 0 else max(0.0, center - half)
    high = 1.0 if successes == n else min(1.0, center + half)
    return low, high


def episodes_from_rollout(
    rollout_data: dict, seeds: Sequence[int | None] | None = None
) -> list[EpisodeResult]:
    """Per-episode results from the dict returned by ``lerobot.scripts.lerobot_eval.rollout``.

    ``rollout_data["success"]`` and ``["done"]`` are (B, T) per-step tensors (``done`` cumulative); steps
    after an episode's first done are ignored (the vector env keeps stepping until all envs are done).
    """
    success = torch.as_tensor(rollout_data["success"]).bool()  # (B, T)
    done = torch.as_tensor(rollout_data["done"]).bool()  # (B, T)
    reward = torch.as_tensor(rollout_data["reward"]).double()  # (B, T)
    if success.shape != done.shape or success.ndim != 2:
        raise ValueError(
            f"rollout 'success' and 'done' must both be (batch, steps), got {tuple(success.shape)} "
            f"and {tuple(done.shape)}"
        )
    batch, steps = success.shape
    if seeds is not None and len(seeds) != batch:
        raise ValueError(f"got {len(seeds)} seeds for a rollout batch of {batch} episodes")
    # First done step per episode; an episode that never reports done ends at the last recorded step.
    any_done = done.any(dim=1)  # (B,)
    last = torch.where(any_done, done.int().argmax(dim=1), torch.full((batch,), steps - 1))  # (B,)
    valid = torch.arange(steps)[None, :] <= last[:, None]  # (B, T)
    anytime = (success & valid).any(dim=1)  # (B,)
    end = success.gather(1, last[:, None]).squeeze(1)  # (B,)
    sum_reward = (reward * valid).sum(dim=1)  # (B,)
    return [
        EpisodeResult(
            seed=None if seeds is None or seeds[i] is None else int(seeds[i]),
            anytime=bool(anytime[i]),
            end=bool(end[i]),
            sum_reward=float(sum_reward[i]),
            length=int(last[i]) + 1,
        )
        for i in range(batch)
    ]


def rate_with_ci(flags: Iterable[bool], confidence: float = CONFIDENCE) -> dict:
    """Success rate of boolean ``flags`` with its Wilson interval."""
    flags = [bool(f) for f in flags]
    k, n = sum(flags), len(flags)
    low, high = wilson_interval(k, n, confidence)
    return {"rate": k / n, "ci_low": low, "ci_high": high, "successes": k, "n": n}


def aggregate(episodes: Sequence[EpisodeResult], confidence: float = CONFIDENCE) -> dict:
    """Anytime and end success (with Wilson CIs) and mean return over one checkpoint's episodes."""
    if len(episodes) == 0:
        raise ValueError("aggregate needs at least one episode result")
    return {
        "n_episodes": len(episodes),
        "confidence": confidence,
        "anytime": rate_with_ci((e.anytime for e in episodes), confidence),
        "end": rate_with_ci((e.end for e in episodes), confidence),
        "avg_sum_reward": float(np.mean([e.sum_reward for e in episodes])),
        "seeds": [e.seed for e in episodes],
    }


def episodes_to_json(episodes: Sequence[EpisodeResult]) -> list[dict]:
    """Episode results as JSON-ready dicts."""
    return [asdict(e) for e in episodes]


def _fmt(metric: dict) -> str:
    return f"{100 * metric['rate']:.1f} [{100 * metric['ci_low']:.1f}, {100 * metric['ci_high']:.1f}]"


def markdown_table(results: dict[str, dict]) -> str:
    """Markdown table of ``{label: aggregate(...)}``: end and anytime success in % with 95% CIs."""
    lines = [
        "| policy | episodes | end success % [95% CI] | anytime success % [95% CI] | avg return |",
        "|---|---:|---:|---:|---:|",
    ]
    for label, agg in results.items():
        lines.append(
            f"| {label} | {agg['n_episodes']} | {_fmt(agg['end'])} | {_fmt(agg['anytime'])} "
            f"| {agg['avg_sum_reward']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def auc(score: np.ndarray, label: np.ndarray) -> float:
    """P(score of a positive > score of a negative) + P(tie) / 2 (Mann-Whitney); NaN without both classes.
    score (N,), label (N,) bool."""
    pos, neg = score[label], score[~label]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    diff = pos[:, None] - neg[None]  # (P, N)
    return float((diff > 0).mean() + 0.5 * (diff == 0).mean())


def paired_sign_test(a: Sequence[bool], b: Sequence[bool]) -> dict:
    """Exact two-sided sign test on paired outcomes (same seeds): does ``b`` succeed more often than ``a``?

    Only discordant pairs count: n_b = episodes where only b succeeds, n_a = only a. Under H0 each discordant
    pair goes either way with probability 1/2, so
    p = min(1, 2 * P[Binomial(n_a + n_b, 1/2) <= min(n_a, n_b)]).
    """
    if len(a) != len(b):
        raise ValueError(f"paired_sign_test needs outcomes on the same episodes, got {len(a)} and {len(b)}")
    only_a = sum(bool(x) and not bool(y) for x, y in zip(a, b, strict=True))
    only_b = sum(bool(y) and not bool(x) for x, y in zip(a, b, strict=True))
    n, k = only_a + only_b, min(only_a, only_b)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n if n else 1.0
    return {"only_a": only_a, "only_b": only_b, "p_value": min(1.0, 2.0 * tail)}


def paired_table(results: dict[str, dict], baseline: str) -> str:
    """Markdown table of every other variant against ``baseline`` on the seeds both ran (paired sign test)."""
    lines = [
        f"| vs {baseline} | paired episodes | metric | {baseline} | this | only {baseline} | only this "
        "| sign-test p |",
        "|---|---:|---|---:|---:|---:|---:|---:|",
    ]
    for label, res in results.items():
        if label == baseline:
            continue
        for metric in ("end", "anytime"):
            theirs, ours = _paired_outcomes(results[baseline], res, metric)
            if not ours:  # no seed in common
                break
            t = paired_sign_test(theirs, ours)
            lines.append(
                f"| {label} | {len(ours)} | {metric} | {sum(theirs)} | {sum(ours)} | {t['only_a']} "
                f"| {t['only_b']} | {t['p_value']:.3g} |"
            )
    return "\n".join(lines) + "\n"


def _paired_outcomes(base: dict, other: dict, metric: str) -> tuple[list[bool], list[bool]]:
    """(baseline's, other's) ``metric`` on the seeds both results ran, in the other's order."""
    by_seed = {e["seed"]: e for e in base["episodes"]}
    common = [e for e in other["episodes"] if e["seed"] in by_seed]
    return [by_seed[e["seed"]][metric] for e in common], [e[metric] for e in common]


def pooled_paired_table(runs: dict[str, dict[str, dict]], baseline: str) -> str:
    """Markdown table of every policy label against ``baseline`` inside each run (``{run: {label: result}}``,
    e.g. trainings with other seeds), the pairs of all runs that have both pooled into one sign test."""
    for run, results in runs.items():
        if baseline not in results:
            raise ValueError(f"run {run!r} has no policy {baseline!r} (it has {sorted(results)}); "
                             "pass a --baseline every run has")
    labels = list(dict.fromkeys(label for results in runs.values() for label in results if label != baseline))
    lines = [
        f"| vs {baseline}, pooled | runs | paired episodes | metric | {baseline} | this | only {baseline} "
        "| only this | sign-test p |",
        "|---|---:|---:|---|---:|---:|---:|---:|---:|",
    ]
    for label in labels:
        having = [results for results in runs.values() if label in results]
        for metric in ("end", "anytime"):
            theirs, ours = [], []
            for results in having:
                a, b = _paired_outcomes(results[baseline], results[label], metric)
                theirs += a
                ours += b
            t = paired_sign_test(theirs, ours)
            lines.append(
                f"| {label} | {len(having)} | {len(ours)} | {metric} | {sum(theirs)} | {sum(ours)} "
                f"| {t['only_a']} | {t['only_b']} | {t['p_value']:.3g} |"
            )
    return "\n".join(lines) + "\n"
