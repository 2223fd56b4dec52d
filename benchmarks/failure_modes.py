"""Where episodes fail: each policy's episodes split by the last task phase they reached (PickCube-style
tasks).

Every episode falls in the first class that matches, from ManiSkill's per-step task flags (``is_grasped``,
``is_obj_placed``; success also needs ``is_robot_static``) recorded by the CPU env:

- ``end success``: success at the last step;
- ``reached, then lost``: success at some step, not at the last;
- ``placed, never at rest``: the object was at the goal but the arm never at rest there;
- ``grasped, never placed``: grasped at some step, never at the goal;
- ``never grasped``.

Same options as ``flowmpc-eval`` (``EvalConfig``: ``--policy.path``/``--label`` pairs, ``--modes``,
``--policy.<field>`` overrides for every checkpoint, ``--env.*``, ``--n_episodes``, ``--seed``,
``--batch_size``); every policy runs on the same seeds. Prints a table (counts per class) and, with
``--output_dir``, writes ``failure_modes.json`` with every episode's class and per-step flags.

    python benchmarks/failure_modes.py --env.type=maniskill --env.obs_mode=state --env.sim_backend=cpu \\
        --n_episodes=100 --batch_size=10 --seed=200000 \\
        --policy.path=outputs/demo/fm/checkpoints/last/pretrained_model --label=FM \\
        --policy.path=outputs/demo/flowmpc_online/checkpoints/last/pretrained_model --label=FlowMPC
"""

from __future__ import annotations

import json
import sys

from lerobot.envs import close_envs, make_env
from lerobot.utils.random_utils import set_seed

from lerobot_flowmpc.atomic import atomic_dir
from lerobot_flowmpc.eval.cli import build_variants
from lerobot_flowmpc.eval.config import parse_eval_cli
from lerobot_flowmpc.eval.rollouts import evaluate_policy, load_policy

CLASSES = ("end success", "reached, then lost", "placed, never at rest", "grasped, never placed",
           "never grasped")


def classify(success: list[bool], flags: list[dict[str, bool]]) -> str:
    """The class of one episode from its per-step success and ManiSkill task flags."""
    if success and success[-1]:
        return CLASSES[0]
    if any(success):
        return CLASSES[1]
    if any(f.get("is_obj_placed", False) for f in flags):
        return CLASSES[2]
    if any(f.get("is_grasped", False) for f in flags):
        return CLASSES[3]
    return CLASSES[4]


def run(argv: list[str] | None = None) -> dict[str, list[dict]]:
    args = parse_eval_cli(argv)
    env_cfg = args.env
    if env_cfg.sim_backend == "gpu":
        raise SystemExit("failure_modes reads per-step flags from the CPU env: pass --env.sim_backend=cpu")
    variants = build_variants(args)
    if not variants:
        raise SystemExit("nothing to analyse: pass --policy.path=<checkpoint> (repeatable)")
    envs = make_env(env_cfg, n_envs=min(args.batch_size, args.n_episodes))
    vec_env = next(iter(next(iter(envs.values())).values()))
    results: dict[str, list[dict]] = {}
    try:
        for variant in variants:
            set_seed(args.seed)
            policy, pre, post, env_pre, env_post = load_policy(variant, env_cfg, args.device)
            episodes: list[dict] = []

            def record(data: dict, seeds: list[int], episodes=episodes) -> None:
                success = data["success"].bool()  # (B, T); T = the episode length for time-limited envs
                for i, seed in enumerate(seeds):
                    flags = vec_env.envs[i].finished_task_flags
                    steps = success[i, : len(flags)].tolist()
                    episodes.append({"seed": seed, "class": classify(steps, flags), "success": steps,
                                     "flags": flags})

            evaluate_policy(policy, pre, post, env_pre, env_post, vec_env, args.n_episodes, args.seed, record)
            results[variant.label] = episodes[: args.n_episodes]
            del policy
    finally:
        close_envs(envs)
    print(f"Seeds {args.seed}-{args.seed + args.n_episodes - 1}, episodes by the last task phase reached:\n")
    print("| policy | " + " | ".join(CLASSES) + " |")
    print("| --- |" + " ---: |" * len(CLASSES))
    for label, episodes in results.items():
        counts = [sum(e["class"] == c for e in episodes) for c in CLASSES]
        print(f"| {label} | " + " | ".join(f"{k}/{len(episodes)}" for k in counts) + " |")
    if args.output_dir is not None:
        with atomic_dir(args.output_dir) as tmp:
            (tmp / "failure_modes.json").write_text(json.dumps({"argv": argv or sys.argv[1:],
                                                                "results": results}))
    return results


if __name__ == "__main__":
    run()
