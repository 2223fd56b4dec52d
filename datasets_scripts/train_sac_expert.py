"""Train a SAC expert on ManiSkill's privileged state (dense reward), resumable.

Example (CPU sim, about 30 minutes on a 2-core machine):
    python datasets_scripts/train_sac_expert.py --env_id=PickCube-v1 --total_steps=60000 \
        --output_dir=outputs/sac_pickcube
Continue the same run for longer:
    python datasets_scripts/train_sac_expert.py --output_dir=outputs/sac_pickcube --total_steps=120000 --resume
GPU sim (many envs in one process):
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
