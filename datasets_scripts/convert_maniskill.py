#!/usr/bin/env python
"""Convert a ManiSkill trajectory (.h5 + .json) into a LeRobotDataset v3
(logic: lerobot_flowmpc.datasets.convert).

Example:
    python datasets_scripts/convert_maniskill.py demos/PickCube-v1/trajectory.rgb.pd_ee_delta_pos.h5 \
        --root outputs/datasets/pickcube_rgb --repo_id local/pickcube_rgb
"""

from __future__ import annotations

import argparse
import sys

from lerobot_flowmpc.datasets.convert import convert_maniskill
from lerobot_flowmpc.datasets.writer_options import add_writer_args, writer_options_from_args
from lerobot_flowmpc.datasets.writing import quiet_writer_logs


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("traj_path", help="ManiSkill .h5 trajectory file (its .json must sit beside it)")
    p.add_argument("--root", required=True, help="output dataset folder (must not exist)")
    p.add_argument("--repo_id", default="local/maniskill_demos", help="dataset repo id (user/name)")
    p.add_argument(
        "--obs_mode",
        choices=["rgb", "state"],
        default=None,
        help="env obs mode of the dataset (default: rgb if the file has cameras, else state)",
    )
    p.add_argument(
        "--privileged_state",
        action="store_true",
        help="also write observation.environment_state (ManiSkill's flat privileged state)",
    )
    p.add_argument(
        "--reward_mode",
        default="sparse",
        choices=["sparse", "dense", "normalized_dense"],
        help="sparse: binary, from the file or derived from its success flags",
    )
    p.add_argument("--only_successful", action="store_true", help="keep only episodes successful at the end")
    p.add_argument("--max_episodes", type=int, default=None, help="convert only the first N episodes")
    add_writer_args(p)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        writer = writer_options_from_args(args)
        quiet_writer_logs()
        res = convert_maniskill(
            args.traj_path,
            args.root,
            repo_id=args.repo_id,
            obs_mode=args.obs_mode,
            privileged_state=args.privileged_state,
            reward_mode=args.reward_mode,
            use_videos=not args.image,
            only_successful=args.only_successful,
            max_episodes=args.max_episodes,
            writer=writer,
        )
    except (ValueError, FileExistsError) as err:
        raise SystemExit(f"error: {err}") from None
    print(
        f"wrote {res.num_episodes} episodes / {res.num_frames} frames to {res.root} "
        f"({res.num_frames / max(res.seconds, 1e-9):.0f} frames/s)"
    )
    if args.push_to_hub:
        from lerobot_flowmpc.datasets.collect import push_dataset

        push_dataset(args.repo_id, res.root, private=args.private)
    return 0


if __name__ == "__main__":
    sys.exit(main())
