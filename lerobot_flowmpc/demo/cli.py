"""``python -m lerobot_flowmpc.demo`` (``make demo``): ``DemoConfig`` from the command line, then every stage.

    python -m lerobot_flowmpc.demo                                  # about 20 minutes on a 2-core CPU
    python -m lerobot_flowmpc.demo --size.type=toy                  # a pipeline check in a few minutes
    python -m lerobot_flowmpc.demo --size.fm_steps=300 --obs_mode=rgb --output_dir=outputs/demo/rgb
    python -m lerobot_flowmpc.demo --expert=sac --expert_path=outputs/sac/pickcube   # the paper's data path

``--help`` lists every option (``--size.*`` of the chosen ``--size.type``) with its default;
``--config_path=<file>.json`` reads them from a file.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

from lerobot_flowmpc.cli_config import parse_cli
from lerobot_flowmpc.demo.config import DemoConfig
from lerobot_flowmpc.demo.pipeline import run_demo


def run_config(cfg: DemoConfig) -> dict:
    """Every stage with `cfg`'s settings (a new ``outputs/demo/<time>`` folder when none is given)."""
    output_dir = cfg.output_dir or Path("outputs/demo") / time.strftime("%Y-%m-%d_%H-%M-%S")
    return run_demo(output_dir, cfg.size, obs_mode=cfg.obs_mode, seed=cfg.seed, quiet=cfg.quiet,
                    flowmpc_mode=cfg.flowmpc_mode, ablations=cfg.ablations, rerank=cfg.rerank,
                    rerank_rule=cfg.rerank_rule,
                    control=cfg.control, expert=cfg.expert, expert_path=cfg.expert_path,
                    world_model=cfg.world_model, horizon=cfg.horizon, task=cfg.task, eval_jobs=cfg.eval_jobs,
                    reward_mode=cfg.reward_mode, eval_seed=cfg.eval_seed)


def main(argv: Sequence[str] | None = None) -> dict:
    return run_config(parse_cli(DemoConfig, argv))


__all__ = ["main", "run_config"]
