"""Evaluation during online training: the policy on the run's fixed evaluation seeds with exploration off
(FlowMPC: optionally in another planner mode, e.g. ``fm_only`` for the FM alone), as success-curve numbers."""

import random
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import torch

from lerobot_flowmpc.eval.metrics import aggregate
from lerobot_flowmpc.eval.rollouts import evaluate_policy


@contextmanager
def rng_preserved(policy) -> Iterator[None]:
    """Put back the policy's own generator (``policy.generator``, when it has one) and the global torch, NumPy
    and ``random`` states when the block ends: an evaluation then draws nothing from the run, and the
    collection of a run with periodic evaluations is the same as without them."""
    gen = getattr(policy, "generator", None)
    saved = (torch.get_rng_state(), np.random.get_state(), random.getstate(),
             None if gen is None else gen.get_state())
    try:
        yield
    finally:
        torch.set_rng_state(saved[0])
        np.random.set_state(saved[1])
        random.setstate(saved[2])
        if gen is not None:
            gen.set_state(saved[3])


def evaluate_planner(
    policy, preprocessor, postprocessor, env_pre, env_post, vec_env, n_episodes: int, seed: int,
    mode: str | None = None,
) -> dict:
    """``n_episodes`` on seeds ``seed ..`` with ``policy.explore`` off and ``policy.config.mode = mode`` (when
    given), both restored after, as are the random states (``rng_preserved``); returns end/anytime success
    with 95% CIs, average return and episodes."""
    explore = getattr(policy, "explore", None)
    if explore is not None:
        policy.explore = False
    own_mode = policy.config.mode if mode is not None else None
    if mode is not None:
        policy.config.mode = mode
    policy.eval()
    try:
        with rng_preserved(policy):
            eps = evaluate_policy(
                policy, preprocessor, postprocessor, env_pre, env_post, vec_env, n_episodes, seed
            )
    finally:
        if explore is not None:
            policy.explore = explore
        if own_mode is not None:
            policy.config.mode = own_mode
    agg = aggregate(eps)
    return {"eval_end_success": agg["end"]["rate"], "eval_anytime_success": agg["anytime"]["rate"],
            "eval_end_ci": [agg["end"]["ci_low"], agg["end"]["ci_high"]],
            "eval_anytime_ci": [agg["anytime"]["ci_low"], agg["anytime"]["ci_high"]],
            "eval_avg_return": agg["avg_sum_reward"], "eval_episodes": agg["n_episodes"]}
