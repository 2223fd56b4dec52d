#!/usr/bin/env python
"""`flowmpc-convert`: ManiSkill .h5 -> LeRobotDataset (options: --help; lerobot_flowmpc.datasets.cli)."""

import sys

from lerobot_flowmpc.datasets.cli import convert_main

if __name__ == "__main__":
    sys.exit(convert_main())
