"""The scripted privileged expert on real ManiSkill PickCube-v1 (CPU)."""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_flowmpc.envs.configuration_maniskill import ManiSkillEnvConfig
from lerobot_flowmpc.envs.maniskill import make_vector_env, state_layout
from lerobot_flowmpc.experts.scripted import APPROACH, ScriptedPickExpert

SEEDS = [11, 12]


@pytest.mark.parametrize("control_mode", ["pd_ee_delta_pos", "pd_ee_delta_pose"])
def test_expert_succeeds_within_50_steps_and_batch_equals_loop(control_mode):
    cfg = ManiSkillEnvConfig(obs_mode="state", privileged_state=True, render=False, sim_backend="cpu",
                             control_mode=control_mode)
    env = make_vector_env(cfg, n_envs=len(SEEDS))
    try:
        batched = ScriptedPickExpert(cfg.task, control_mode)
        singles = [ScriptedPickExpert(cfg.task, control_mode) for _ in SEEDS]
        obs, _ = env.reset(seed=SEEDS)
        first_success = np.full(len(SEEDS), -1)
        for t in range(cfg.episode_length):
            state = obs["environment_state"]
            action = batched.act(state)
            assert action.shape == (len(SEEDS), cfg.action_dim) and action.dtype == np.float32
            assert np.all(np.abs(action) <= 1.0)
            loop = np.concatenate([e.act(state[i : i + 1]) for i, e in enumerate(singles)])
            np.testing.assert_array_equal(action, loop)  # per-env phase machines: batch == loop
            obs, _, _, truncated, info = env.step(action)
            first_success[(first_success < 0) & info["is_success"]] = t + 1
        assert (first_success > 0).all(), first_success
        assert info["final_info"]["success_at_end"].all()  # it also stays still at the goal
    finally:
        env.close()


def test_expert_reset_selected_envs_and_bad_inputs():
    expert = ScriptedPickExpert("PickCube-v1", "pd_ee_delta_pos")
    with pytest.raises(ValueError, match=r"shape \(N, 42\).*got \(3, 41\)"):
        expert.act(np.zeros((3, 41), np.float32))
    with pytest.raises(ValueError, match="supports control modes.*'pd_joint_delta_pos'"):
        ScriptedPickExpert("PickCube-v1", "pd_joint_delta_pos")
    with pytest.raises(ValueError, match="supports tasks.*'StackCube-v1'"):
        ScriptedPickExpert("StackCube-v1")
    expert.act(np.zeros((3, 42), np.float32))
    expert.phase[:] = 3
    expert.reset([1])
    assert expert.phase.tolist() == [3, APPROACH, 3]
    expert.reset()
    assert expert.phase is None


def test_the_observation_after_reset_does_not_depend_on_the_episode_before():
    cfg = ManiSkillEnvConfig(obs_mode="state", privileged_state=True, render=False, sim_backend="cpu")
    env = make_vector_env(cfg, n_envs=1)
    try:
        fresh, _ = env.reset(seed=[SEEDS[0]])
        expert = ScriptedPickExpert(cfg.task, cfg.control_mode)
        obs = fresh
        for _ in range(cfg.episode_length):  # the expert ends its episode holding the cube at the goal
            obs, _, _, _, info = env.step(expert.act(obs["environment_state"]))
        grasped = state_layout(cfg.task)["extra/is_grasped"]
        # the episode ended grasping, which ManiSkill alone still reports after reset (envs/contact_flags.py)
        assert info["final_obs"][0]["environment_state"][grasped] == 1.0
        assert obs["environment_state"][0, grasped] == 0.0  # the same-step autoreset's first observation
        again, _ = env.reset(seed=[SEEDS[0]])
        np.testing.assert_array_equal(again["environment_state"], fresh["environment_state"])
    finally:
        env.close()
