"""The evaluation API in one namespace (``from lerobot_flowmpc.eval import evaluate``), and
``python -m lerobot_flowmpc.eval.evaluate``, the same command as ``flowmpc-eval``.

Where each part lives: ``rollouts`` (loading and rolling out checkpoints), ``outputs`` (result files),
``plots``, ``config`` (the options, ``EvalConfig``) and ``cli`` (the command line).
"""

from lerobot_flowmpc.eval.cli import build_variants, cli, main
from lerobot_flowmpc.eval.config import PLANNER_MODES, EvalConfig, EvalPolicyConfig, parse_eval_cli
from lerobot_flowmpc.eval.outputs import config_metadata, write_outputs
from lerobot_flowmpc.eval.plots import plot_comparison, plot_curves
from lerobot_flowmpc.eval.rollouts import (
    Variant,
    evaluate_policy,
    evaluate_variants,
    find_checkpoints,
    load_policy,
    parse_env_config,
)

__all__ = [
    "PLANNER_MODES",
    "EvalConfig",
    "EvalPolicyConfig",
    "Variant",
    "build_variants",
    "cli",
    "config_metadata",
    "evaluate_policy",
    "evaluate_variants",
    "find_checkpoints",
    "load_policy",
    "main",
    "parse_env_config",
    "parse_eval_cli",
    "plot_comparison",
    "plot_curves",
    "write_outputs",
]

if __name__ == "__main__":
    cli()
