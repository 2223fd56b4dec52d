"""The evaluation API in one namespace (``from lerobot_flowmpc.eval import evaluate``), and
``python -m lerobot_flowmpc.eval.evaluate``, the same command as ``flowmpc-eval``.

Where each part lives: ``rollouts`` (loading and rolling out checkpoints), ``outputs`` (result files),
``plots``, ``config_file`` (``--config_path`` JSON to flags) and ``cli`` (the command line).
"""

from lerobot_flowmpc.eval.cli import PLANNER_MODES, build_parser, build_variants, cli, main, parse_args
from lerobot_flowmpc.eval.config_file import CONFIG_KEYS, config_file_argv, expand_config_path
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
    "CONFIG_KEYS",
    "PLANNER_MODES",
    "Variant",
    "build_parser",
    "build_variants",
    "cli",
    "config_file_argv",
    "config_metadata",
    "evaluate_policy",
    "evaluate_variants",
    "expand_config_path",
    "find_checkpoints",
    "load_policy",
    "main",
    "parse_args",
    "parse_env_config",
    "plot_comparison",
    "plot_curves",
    "write_outputs",
]

if __name__ == "__main__":
    cli()
