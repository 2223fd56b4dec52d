"""Evaluation during online training: the policy on the run's fixed evaluation seeds with exploration off
(FlowMPC: optionally in another planner mode, e.g. ``fm_only`` for the FM alone), as success-curve numbers."""

from lerobot_flowmpc.eval.metrics import aggregate
from lerobot_flowmpc.eval.rollouts import evaluate_policy


def evaluate_planner(
    policy, preprocessor, postprocessor, env_pre, env_post, vec_env, n_episodes: int, seed: int,
    mode: str | None = None,
) -> dict:
    """``n_episodes`` on seeds ``seed ..`` with ``policy.explore`` off and ``policy.config.mode = mode`` (when
    given), both restored after; returns end/anytime success with 95% CIs, average return and episodes."""
    explore = getattr(policy, "explore", None)
    if explore is not None:
        policy.explore = False
    own_mode = policy.config.mode if mode is not None else None
    if mode is not None:
        policy.config.mode = mode
    policy.eval()
    try:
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
