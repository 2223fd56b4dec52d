"""``flowmpc-train-sac``: train a SAC expert on ManiSkill's privileged state (dense reward), resumable.

Every field of `SACConfig` is an option (``--help`` lists them with their defaults); ``--config_path=<file>``
reads them from a JSON or YAML file, flags beside it override it. CPU recipe used for PickCube-v1 (stops
itself after 29 minutes; run it again with ``--resume=true`` to continue)::

    flowmpc-train-sac --env.task=PickCube-v1 --env.control_mode=pd_ee_delta_pos \\
        --n_envs=2 --total_steps=500000 --time_limit_s=1740 --hidden_dims=[256,256] --batch_size=128 \\
        --utd_ratio=1.0 --learning_starts=2000 --buffer_size=500000 --eval_freq=5000 --eval.n_episodes=10 \\
        --save_freq=5000 --seed=0 --output_dir=outputs/sac_pickcube

(evaluate with benchmarks/bench_sac_expert.py). GPU sim (many envs in one physx_cuda process)::

    flowmpc-train-sac --env.sim_backend=gpu --n_envs=32 --device=cuda ...
"""

from __future__ import annotations

import json
from collections.abc import Sequence

from lerobot_flowmpc.cli_config import parse_cli

from .config import SACConfig
from .training import train


def main(argv: Sequence[str] | None = None) -> dict:
    """Parse `argv` (default: the command line), train, print and return the final result."""
    cfg = parse_cli(SACConfig, argv)
    try:
        result = train(cfg)
    except (ValueError, FileNotFoundError, FileExistsError) as e:
        raise SystemExit(f"error: {e}") from None
    print(json.dumps(result, default=float))
    return result


def cli() -> None:
    """The console entry (its exit status is 0 on success)."""
    main()


__all__ = ["cli", "main"]

if __name__ == "__main__":
    cli()
