"""Anytime / end success of the scripted privileged expert over N seeds, with 95% Wilson intervals.

    python benchmarks/bench_scripted_expert.py --task=PickCube-v1 --n_episodes=100 \\
        --control_mode=[pd_ee_delta_pos,pd_ee_delta_pose]

``--help`` lists the options (``ScriptedExpertBenchConfig``).
"""

import math
import time
from dataclasses import dataclass, field

import numpy as np
from tqdm import trange

from lerobot_flowmpc.cli_config import parse_cli
from lerobot_flowmpc.compat import reports_errors
from lerobot_flowmpc.envs.configuration_maniskill import ManiSkillEnvConfig
from lerobot_flowmpc.envs.maniskill import make_vector_env
from lerobot_flowmpc.eval.metrics import wilson_interval as wilson
from lerobot_flowmpc.experts.scripted import ScriptedPickExpert


@dataclass
class ScriptedExpertBenchConfig:
    """Anytime / end success of the scripted privileged expert, one row per control mode."""

    # ManiSkill task.
    task: str = "PickCube-v1"
    # Control modes to evaluate, one table row each (e.g. --control_mode=[pd_ee_delta_pos]).
    control_mode: list[str] = field(default_factory=lambda: ["pd_ee_delta_pos", "pd_ee_delta_pose"])
    # Episodes per control mode (seeds seed .. seed + n_episodes - 1).
    n_episodes: int = 100
    # Parallel envs.
    n_envs: int = 10
    # First env seed.
    seed: int = 0

    @reports_errors
    def __post_init__(self) -> None:
        if not self.control_mode:
            raise ValueError("control_mode=[]: name at least one control mode; fix --control_mode")


def run(task: str, control_mode: str, episodes: int, n_envs: int, start_seed: int) -> dict:
    """Roll the expert out on `episodes` consecutive seeds; returns per-episode metrics."""
    cfg = ManiSkillEnvConfig(
        task=task, control_mode=control_mode, obs_mode="state", privileged_state=True, render=False,
        sim_backend="cpu",
    )
    env = make_vector_env(cfg, n_envs)
    expert = ScriptedPickExpert(task, control_mode)
    once, at_end, first_success = [], [], []
    t0 = time.perf_counter()
    for b in trange(math.ceil(episodes / n_envs), desc=f"{task} {control_mode}"):
        seeds = [start_seed + b * n_envs + i for i in range(n_envs)]
        obs, _ = env.reset(seed=seeds)
        expert.reset()
        first = np.full(n_envs, -1)
        for t in range(cfg.episode_length):
            obs, _, _, truncated, info = env.step(expert.act(obs["environment_state"]))
            hit = np.asarray(info["is_success"]) & (first < 0)
            first[hit] = t + 1
            if truncated.any():
                fin = info["final_info"]
                once.extend(fin["success_once"].tolist())
                at_end.extend(fin["success_at_end"].tolist())
                first_success.extend(first.tolist())
    env.close()
    wall = time.perf_counter() - t0
    return dict(once=np.array(once[:episodes]), end=np.array(at_end[:episodes]),
                first=np.array(first_success[:episodes]), wall=wall)


def main(argv: list[str] | None = None) -> None:
    args = parse_cli(ScriptedExpertBenchConfig, argv)
    rows = []
    for mode in args.control_mode:
        r = run(args.task, mode, args.n_episodes, args.n_envs, args.seed)
        n = len(r["once"])
        k1, k2 = int(r["once"].sum()), int(r["end"].sum())
        solved = r["first"][r["first"] > 0]
        rows.append((mode, n, k1, wilson(k1, n), k2, wilson(k2, n),
                     float(np.median(solved)) if len(solved) else float("nan"), r["wall"]))
    print(f"\n{args.task}, seeds {args.seed}..{args.seed + args.n_episodes - 1}, "
          f"episode length 50, terminations ignored")
    print(f"{'control mode':<18} {'n':>4} {'anytime success [95% CI]':>28} {'end success [95% CI]':>28} "
          f"{'median 1st succ step':>21} {'wall s':>7}")
    for mode, n, k1, ci1, k2, ci2, med, wall in rows:
        print(f"{mode:<18} {n:>4} {f'{k1/n:.3f} [{ci1[0]:.3f}, {ci1[1]:.3f}]':>28} "
              f"{f'{k2/n:.3f} [{ci2[0]:.3f}, {ci2[1]:.3f}]':>28} {med:>21.1f} {wall:>7.1f}")


if __name__ == "__main__":
    main()
