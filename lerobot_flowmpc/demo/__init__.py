"""The whole FlowMPC pipeline in one command (``python -m lerobot_flowmpc.demo``, ``make demo``).

``config`` (``DemoConfig`` and the stage sizes ``FULL``, ``TOY``, ``BENCH``), ``pipeline`` (``run_demo``: the
stages), ``processes`` (the stages' subprocesses; the evaluation split into seed ranges) and ``cli`` (the
command line).
"""

from lerobot_flowmpc.demo.config import BENCH, FULL, TOY, DemoConfig, DemoSize
from lerobot_flowmpc.demo.pipeline import PLANNER_FLAGS, SAC_RECIPE, run_demo

__all__ = ["BENCH", "FULL", "PLANNER_FLAGS", "SAC_RECIPE", "TOY", "DemoConfig", "DemoSize", "run_demo"]
