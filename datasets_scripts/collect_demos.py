#!/usr/bin/env python
"""Record expert demonstrations in the `maniskill` env as a LeRobotDataset v3
(logic: lerobot_flowmpc.datasets.collect).

Examples:
    python datasets_scripts/collect_demos.py --episodes 100 --root outputs/datasets/pickcube_rgb
    python datasets_scripts/collect_demos.py --expert sac --expert_path outputs/sac/checkpoints/last \
        --obs_mode state --episodes 500 --keep_only_successful --root outputs/datasets/pickcube_state
"""

from __future__ import annotations

import argparse
import sys

from lerobot_flowmpc.datasets.collect import EXPERTS, SUCCESS_CRITERIA, collect_demos, push_dataset
from lerobot_flowmpc.datasets.writer_options import add_writer_args, writer_options_from_args
from lerobot_flowmpc.datasets.writing import quiet_writer_logs
from lerobot_flowmpc.envs.configuration_maniskill import (
    CONTROL_MODE_ACTION_DIM,
    OBS_MODES,
    REWARD_MODES,
    ManiSkillEnvConfig,
)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", required=True, help="output dataset folder (must not exist)")
    p.add_argument("--repo_id", default="local/maniskill_demos", help="dataset repo id (user/name)")
    p.add_argument("--episodes", type=int, default=10, help="number of episodes to write")
    p.add_argument("--seed", type=int, default=0, help="episode i is reset with seed + i")
    p.add_argument("--expert", choices=EXPERTS, default="scripted", help="who acts")
    p.add_argument("--expert_path", default=None, help="SAC checkpoint dir (with --expert=sac)")
    p.add_argument("--keep_only_successful", action="store_true", help="discard failed episodes")
    p.add_argument("--action_noise", type=float, default=0.0,
                   help="std of Gaussian noise on the executed+recorded expert actions (DART-style coverage "
                   "for world-model training); 0 = clean expert")
    p.add_argument(
        "--success_criterion",
        choices=SUCCESS_CRITERIA,
        default="at_end",
        help="what counts as success: at the last step, or at any step",
    )
    p.add_argument(
        "--max_attempts", type=int, default=None, help="rollout cap (default 3x episodes if filtering)"
    )
    p.add_argument("--task", default="PickCube-v1", help="ManiSkill task id")
    p.add_argument("--obs_mode", choices=OBS_MODES, default="rgb", help="env obs mode")
    p.add_argument("--control_mode", choices=list(CONTROL_MODE_ACTION_DIM), default="pd_ee_delta_pos")
    p.add_argument("--reward_mode", choices=REWARD_MODES, default="sparse", help="sparse = binary (paper)")
    p.add_argument(
        "--camera_width", type=int, default=128, help="camera width in pixels (match the env config)"
    )
    p.add_argument("--camera_height", type=int, default=128, help="camera height in pixels")
    p.add_argument("--episode_length", type=int, default=50, help="steps per episode")
    p.add_argument("--privileged_state", action="store_true", help="also store observation.environment_state")
    add_writer_args(p)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        writer = writer_options_from_args(args)
        quiet_writer_logs()
        env_cfg = ManiSkillEnvConfig(
            task=args.task,
            obs_mode=args.obs_mode,
            control_mode=args.control_mode,
            reward_mode=args.reward_mode,
            camera_width=args.camera_width,
            camera_height=args.camera_height,
            episode_length=args.episode_length,
            privileged_state=args.privileged_state,
            sim_backend="cpu",
        )
        res = collect_demos(
            env_cfg,
            args.root,
            args.episodes,
            repo_id=args.repo_id,
            expert=args.expert,
            expert_path=args.expert_path,
            seed=args.seed,
            keep_only_successful=args.keep_only_successful,
            success_criterion=args.success_criterion,
            max_attempts=args.max_attempts,
            use_videos=not args.image,
            writer=writer,
            action_noise=args.action_noise,
        )
    except (ValueError, FileExistsError, RuntimeError) as err:
        raise SystemExit(f"error: {err}") from None
    print(
        f"wrote {res.num_episodes} episodes / {res.num_frames} frames to {res.root} in {res.seconds:.1f} s; "
        f"success rate {res.success_rate:.1%} over {res.attempts} rollouts"
    )
    if args.push_to_hub:
        push_dataset(args.repo_id, res.root, private=args.private)
    return 0


if __name__ == "__main__":
    sys.exit(main())
