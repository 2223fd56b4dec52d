#!/usr/bin/env python
"""`flowmpc-train-sac`: train a SAC expert (options: --help; lerobot_flowmpc.experts.sac.cli)."""

from lerobot_flowmpc.experts.sac.cli import cli

if __name__ == "__main__":
    cli()
