#!/usr/bin/env python
"""`flowmpc-collect`: expert demonstrations -> LeRobotDataset (options: --help;
lerobot_flowmpc.datasets.cli)."""

import sys

from lerobot_flowmpc.datasets.cli import collect_main

if __name__ == "__main__":
    sys.exit(collect_main())
