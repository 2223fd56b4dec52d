"""Train a SAC expert on ManiSkill's privileged state (dense reward), resumable.

CPU recipe used for PickCube-v1 (stops itself after 29 minutes; run it again with --resume to continue):
    python datasets_scripts/train_sac_expert.py --env_id=PickCube-v1 --control_mode=pd_ee_delta_pos \
        --num_envs=2 --total_steps=500000 --time_limit_s=1740 --hidden_dims=256,256 --batch_size=128 \
        --utd=1.0 --learning_starts=2000 --buffer_size=500000 --eval_every=5000 --eval_episodes=10 \
        --checkpoint_every=5000 --seed=0 --output_dir=outputs/sac_pickcube
    (add --resume to continue the same run; evaluate with benchmarks/bench_sac_expert.py)
GPU sim (many envs in one physx_cuda process):
    python datasets_scripts/train_sac_expert.py --sim_backend=gpu --num_envs=32 --device=cuda ...
Every field of `SACConfig` is a flag (`--help` lists them with their defaults).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import typing

from lerobot_flowmpc.experts.sac import SACConfig, train


def _parse_bool(text: str) -> bool:
    low = text.lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {text!r}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    hints = typing.get_type_hints(SACConfig)
    for f in dataclasses.fields(SACConfig):
        hint, default = hints[f.name], f.default
        if hint is bool:
            parser.add_argument(f"--{f.name}", type=_parse_bool, nargs="?", const=True, default=default,
                                help=f"(default {default})")
        elif typing.get_origin(hint) is tuple:
            parser.add_argument(f"--{f.name}", type=lambda s: tuple(int(v) for v in s.split(",")),
                                default=default, help=f"comma-separated ints (default {','.join(map(str, default))})")
        else:
            parser.add_argument(f"--{f.name}", type=hint, default=default, help=f"(default {default})")
    return parser


def main(argv: list[str] | None = None) -> dict:
    args = build_parser().parse_args(argv)
    try:
        cfg = SACConfig(**vars(args))
        result = train(cfg)
    except (ValueError, FileNotFoundError, FileExistsError) as e:
        raise SystemExit(f"train_sac_expert: {e}") from None
    print(json.dumps(result, default=float))
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
