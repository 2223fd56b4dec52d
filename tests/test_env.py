"""`--env.type=maniskill` on real ManiSkill (CPU): shapes, privileged layout, metrics, errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from lerobot.envs.utils import env_to_policy_features, preprocess_observation

from lerobot_flowmpc.compat import ROLLOUT_EPISODE_LENGTH_ATTR
from lerobot_flowmpc.envs.configuration_maniskill import PROPRIO_KEYS, ManiSkillEnvConfig
from lerobot_flowmpc.envs.contact_flags import ResetContactFlags, reset_contact_flags
from lerobot_flowmpc.envs.maniskill import (
    ManiSkillGPUVectorEnv,
    derive_state_layout,
    make_maniskill_env,
    make_vector_env,
    state_layout,
)
from lerobot_flowmpc.experts.scripted import ScriptedPickExpert

REPO = Path(__file__).resolve().parents[1]
SEEDS = [3, 4]


@pytest.fixture(scope="module")
def rgb_cfg() -> ManiSkillEnvConfig:
    return ManiSkillEnvConfig(
        camera_width=64, camera_height=48, privileged_state=True, render=False, sim_backend="cpu"
    )


@pytest.fixture(scope="module")
def rgb_env(rgb_cfg):
    env = rgb_cfg.create_envs(n_envs=2)["maniskill"][0]
    yield env
    env.close()


@pytest.fixture(scope="module")
def state_cfg() -> ManiSkillEnvConfig:
    return ManiSkillEnvConfig(obs_mode="state", privileged_state=True, render=False, sim_backend="cpu")


@pytest.fixture(scope="module")
def state_env(state_cfg):
    env = make_vector_env(state_cfg, n_envs=2)
    yield env
    env.close()


def _check_obs_against_features(obs: dict, cfg: ManiSkillEnvConfig, n: int) -> None:
    flat = {f"pixels/{k}": v for k, v in obs.get("pixels", {}).items()}
    flat.update({k: v for k, v in obs.items() if k != "pixels"})
    assert set(flat) == set(cfg.features) - {"action"}
    for key, value in flat.items():
        assert value.shape == (n, *cfg.features[key].shape), key
        assert value.dtype == (np.uint8 if key.startswith("pixels/") else np.float32), key


def test_rgb_reset_and_step_match_features(rgb_env, rgb_cfg):
    obs, _ = rgb_env.reset(seed=SEEDS)
    _check_obs_against_features(obs, rgb_cfg, 2)
    assert obs["pixels"]["base_camera"].shape == (2, 48, 64, 3)  # HWC
    assert obs["pixels"]["base_camera"].std() > 0  # a real rendered image, not a blank frame
    action = np.zeros((2, rgb_cfg.features["action"].shape[0]), dtype=np.float32)
    obs, reward, terminated, truncated, info = rgb_env.step(action)
    _check_obs_against_features(obs, rgb_cfg, 2)
    assert reward.shape == (2,) and not terminated.any() and not truncated.any()
    assert info["is_success"].dtype == bool and info["is_success"].shape == (2,)
    # What lerobot-eval feeds the policy has exactly the keys/shapes env_to_policy_features promises.
    policy_obs = preprocess_observation(obs)
    expected = env_to_policy_features(rgb_cfg)
    assert set(policy_obs) == set(expected) - {"action"}
    for key, value in policy_obs.items():
        assert tuple(value.shape[1:]) == tuple(expected[key].shape), key


def test_rgb_state_is_proprio_slice_of_privileged_state(rgb_env, rgb_cfg):
    obs, _ = rgb_env.reset(seed=SEEDS)
    layout = rgb_cfg.state_layout
    expected = np.concatenate([obs["environment_state"][:, layout[k]] for k in PROPRIO_KEYS], axis=1)
    np.testing.assert_array_equal(obs["agent_pos"], expected)
    assert rgb_cfg.features["agent_pos"].shape == (9 + 9 + 7 + 3 + 1,)  # no object pose in rgb mode


def test_privileged_state_equals_maniskill_state_obs_and_layout(rgb_env, state_env, rgb_cfg):
    obs_rgb, _ = rgb_env.reset(seed=SEEDS)
    obs_state, _ = state_env.reset(seed=SEEDS)
    # obs_mode="state" gives ManiSkill's flat state as observation.state; rgb's environment_state is the same
    np.testing.assert_array_equal(obs_rgb["environment_state"], obs_state["agent_pos"])
    np.testing.assert_array_equal(obs_state["environment_state"], obs_state["agent_pos"])
    ms_env = rgb_env.envs[0].ms_env
    assert derive_state_layout(ms_env) == state_layout("PickCube-v1") == rgb_cfg.state_layout
    base = ms_env.unwrapped
    env_state = obs_rgb["environment_state"][0]
    layout = rgb_cfg.state_layout
    truths = {"extra/obj_pose": base.cube.pose.raw_pose, "extra/goal_pos": base.goal_site.pose.p,
              "agent/qpos": base.agent.robot.get_qpos()}
    for name, truth in truths.items():
        np.testing.assert_allclose(env_state[layout[name]], truth[0].numpy(), atol=1e-6, err_msg=name)


def test_vector_env_answers_what_lerobot_eval_asks(rgb_env, rgb_cfg):
    obs, _ = rgb_env.reset(seed=SEEDS)
    assert tuple(rgb_env.call(ROLLOUT_EPISODE_LENGTH_ATTR)) == (50, 50)
    assert rgb_env.unwrapped.metadata["render_fps"] == 20
    assert rgb_env.call("task_description")[0] == rgb_cfg.task_description
    frame = rgb_env.envs[0].render()
    assert frame.dtype == np.uint8 and frame.shape == (48, 64, 3)
    np.testing.assert_array_equal(frame, obs["pixels"]["base_camera"][0])  # render=False: observation camera


def _run_episode(env, cfg, policy) -> dict:
    """Run one full episode on both sub-envs; `policy(t, obs, info) -> actions`. Returns the final info."""
    obs, info = env.reset(seed=SEEDS)
    for t in range(cfg.episode_length):
        obs, _, terminated, truncated, info = env.step(policy(t, obs, info))
        assert not terminated.any()
        assert truncated.all() == (t == cfg.episode_length - 1)
    return info["final_info"]


def test_success_metrics_on_succeeding_and_failing_runs(state_env, state_cfg):
    zero = _run_episode(state_env, state_cfg, lambda t, o, i: np.zeros((2, 4), np.float32))
    assert zero["success_once"].tolist() == [False, False]
    assert zero["success_at_end"].tolist() == [False, False]

    expert = ScriptedPickExpert("PickCube-v1", "pd_ee_delta_pos")
    expert.reset()
    good = _run_episode(state_env, state_cfg, lambda t, o, i: expert.act(o["environment_state"]))
    assert good["success_once"].tolist() == [True, True]
    assert good["success_at_end"].tolist() == [True, True]
    assert good["is_success"].tolist() == [True, True]
    # Each sub-env keeps ManiSkill's per-step task flags of its finished episode (reset in the same step).
    for sub in state_env.envs:
        flags = sub.finished_task_flags
        assert len(flags) == state_cfg.episode_length and sub.task_flags == []
        assert {"success", "is_grasped", "is_obj_placed", "is_robot_static"} <= set(flags[-1])
        assert flags[-1]["success"] and flags[-1]["is_grasped"] and flags[-1]["is_obj_placed"]
        assert not flags[0]["success"] and not flags[0]["is_grasped"]

    # Succeed, then open the gripper and move up: success once, but not at the end.
    expert.reset()
    seen = np.zeros(2, dtype=bool)

    def succeed_then_drop(t, o, info):
        seen[:] |= np.asarray(info.get("is_success", np.zeros(2, bool)))
        act = expert.act(o["environment_state"])
        act[seen] = np.array([0.0, 0.0, 1.0, 1.0], np.float32)
        return act

    dropped = _run_episode(state_env, state_cfg, succeed_then_drop)
    assert dropped["success_once"].tolist() == [True, True]
    assert dropped["success_at_end"].tolist() == [False, False]


def test_gpu_adapter_logic_on_a_cpu_batched_env():
    """The physx_cuda adapter's batching/autoreset/final_info logic, driven by a CPU ManiSkill env."""
    cfg = ManiSkillEnvConfig(obs_mode="state", privileged_state=True, render=False, episode_length=5,
                             sim_backend="cpu")
    env = ManiSkillGPUVectorEnv(cfg, num_envs=1, ms_env=make_maniskill_env(cfg, 1, "cpu"))
    try:
        obs, info = env.reset(seed=[7])
        assert obs["agent_pos"].shape == (1, 42) and obs["agent_pos"].dtype == np.float32
        assert env.call(ROLLOUT_EPISODE_LENGTH_ATTR) == (5,) and env.metadata["render_fps"] == 20
        assert env.call("render")[0].shape == (cfg.camera_height, cfg.camera_width, 3)
        up = np.array([[0.0, 0.0, 1.0, 1.0]], np.float32)
        for _ in range(5):
            obs, reward, terminated, truncated, info = env.step(up)
            assert reward.shape == (1,) and not terminated.any()
        assert truncated.tolist() == [True]
        fin = info["final_info"]
        assert fin["success_once"].tolist() == [False] and fin["success_at_end"].tolist() == [False]
        # same-step autoreset: the arm moved up during the episode, the returned obs is a fresh start
        z = state_layout("PickCube-v1")["extra/tcp_pose"].start + 2
        assert info["final_obs"]["agent_pos"][0, z] > obs["agent_pos"][0, z] + 0.05
        for _ in range(5):
            obs, _, _, truncated, info = env.step(up)
        assert truncated.tolist() == [True]  # the episode counter restarted at the autoreset
    finally:
        env.close()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(task="PickBanana-v9"), "Unknown ManiSkill task 'PickBanana-v9'"),
        (dict(obs_mode="depth"), "Unsupported obs_mode 'depth'"),
        (dict(control_mode="pd_ee_pose"), "Unsupported control_mode 'pd_ee_pose'"),
        (dict(reward_mode="binary"), "Unsupported reward_mode 'binary'"),
        (dict(sim_backend="tpu"), "Unsupported sim_backend 'tpu'"),
        (dict(episode_length=0), "episode_length must be >= 1, got 0"),
    ],
)
def test_bad_config_values_raise_clear_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ManiSkillEnvConfig(**kwargs)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-CUDA error")
def test_gpu_backend_without_cuda_raises():
    with pytest.raises(ValueError, match="needs a CUDA device"):
        make_vector_env(ManiSkillEnvConfig(sim_backend="gpu"), n_envs=2)


def _run_python(code: str, env_updates: dict[str, str], timeout: int = 240) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env.update(env_updates)
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=timeout)


def test_missing_vulkan_driver_gives_one_line_fix(tmp_path):
    code = """
        from lerobot_flowmpc.envs.configuration_maniskill import ManiSkillEnvConfig
        from lerobot_flowmpc.envs.maniskill import make_vector_env
        make_vector_env(ManiSkillEnvConfig(obs_mode="state", sim_backend="cpu"), 1)
    """
    out = _run_python(code, {"VK_ICD_FILENAMES": str(tmp_path / "no_such_icd.json")})
    assert out.returncode != 0
    last = out.stderr.strip().splitlines()[-1]
    assert last.startswith("RuntimeError: ManiSkill found no usable Vulkan driver")
    assert "./setup.sh" in last and "mesa-vulkan-drivers" in last


def _write_synthetic_ycb(asset_dir: Path, half: float = 0.02) -> None:
    """One box "YCB" model in ManiSkill's layout: assets/mani_skill2_ycb/{info_pick_v0.json, models/<id>/}."""
    import trimesh

    root = asset_dir / "data" / "assets" / "mani_skill2_ycb"
    model = root / "models" / "900_test_box"
    model.mkdir(parents=True)
    box = trimesh.creation.box(extents=[2 * half] * 3)
    box.export(model / "collision.ply", encoding="ascii")  # SAPIEN 3.0.3 crashes on trimesh's binary PLY
    box.export(model / "textured.obj")
    bbox = {"min": [-half] * 3, "max": [half] * 3}
    info = {"900_test_box": {"bbox": bbox, "scales": [1.0], "density": 600}}
    (root / "info_pick_v0.json").write_text(json.dumps(info))


def test_pick_single_ycb_missing_assets_then_synthetic_assets(tmp_path):
    asset_dir = tmp_path / "ms_assets"
    code = """
        import json
        import numpy as np
        from lerobot_flowmpc.envs.configuration_maniskill import ManiSkillEnvConfig
        from lerobot_flowmpc.envs.maniskill import make_vector_env
        from lerobot_flowmpc.experts.scripted import ScriptedPickExpert
        cfg = ManiSkillEnvConfig(task="PickSingleYCB-v1", camera_width=32, camera_height=32,
                                 privileged_state=True, render=False, sim_backend="cpu")
        try:
            make_vector_env(cfg, 1)
            missing = None
        except FileNotFoundError as err:
            missing = str(err)
        import sys
        sys.path.insert(0, "tests")
        from test_env import _write_synthetic_ycb
        import os, pathlib
        _write_synthetic_ycb(pathlib.Path(os.environ["MS_ASSET_DIR"]))
        env = make_vector_env(cfg, 1)
        obs, _ = env.reset(seed=[0])
        shapes = {"agent_pos": obs["agent_pos"].shape, "environment_state": obs["environment_state"].shape,
                  "base_camera": obs["pixels"]["base_camera"].shape}
        expert = ScriptedPickExpert("PickSingleYCB-v1", "pd_ee_delta_pos")
        for t in range(cfg.episode_length):
            obs, _, _, truncated, info = env.step(expert.act(obs["environment_state"]))
        fin = info["final_info"]
        print(json.dumps({"missing": missing, "shapes": shapes, "features": {k: list(v.shape) for k, v in
                          cfg.features.items()}, "success_once": bool(fin["success_once"][0]),
                          "success_at_end": bool(fin["success_at_end"][0])}))
    """
    out = _run_python(code, {"MS_ASSET_DIR": str(asset_dir)})
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert "python -m mani_skill.utils.download_asset ycb" in res["missing"]
    expected = {"agent_pos": [1, 29], "environment_state": [1, 45], "base_camera": [1, 32, 32, 3]}
    assert res["shapes"] == expected
    assert res["features"]["environment_state"] == [45] and res["features"]["agent_pos"] == [29]
    assert res["success_once"] and res["success_at_end"]


def test_fps_must_match_control_frequency():
    with pytest.raises(ValueError, match=r"fps=30 differs from PickCube-v1's control frequency 20 Hz"):
        make_maniskill_env(ManiSkillEnvConfig(obs_mode="state", fps=30, render=False), 1, "cpu")


class _StaleFlagEnv(gym.Env):
    """Returns a (3, 4) all-ones flat state from reset, as ManiSkill's stale contact report would."""

    def __init__(self, dict_obs: bool):
        self.dict_obs = dict_obs
        self.state = torch.ones(3, 4)

    def reset(self, *, seed=None, options=None):
        return ({"state": self.state, "sensor_data": {}} if self.dict_obs else self.state), {}


@pytest.mark.parametrize("dict_obs", [False, True])
@pytest.mark.parametrize(("options", "zero_rows"),
                         [(None, [0, 1, 2]), ({"env_idx": torch.tensor([2, 0])}, [0, 2])])
def test_reset_contact_flags_zeroes_the_flag_columns_of_the_reset_rows_only(dict_obs, options, zero_rows):
    inner = _StaleFlagEnv(dict_obs)
    env = ResetContactFlags(inner, [slice(1, 2), slice(3, 4)])
    obs, _ = env.reset(seed=0, options=options)
    state = obs["state"] if dict_obs else obs
    expected = torch.ones(3, 4)
    expected[zero_rows, 1] = 0
    expected[zero_rows, 3] = 0
    assert torch.equal(state, expected)
    assert torch.equal(inner.state, torch.ones(3, 4))  # the wrapped env's tensor is not written to
    if dict_obs:
        assert obs["sensor_data"] == {}


def test_reset_contact_flags_keeps_the_flags_of_a_reset_to_saved_states():
    env = ResetContactFlags(_StaleFlagEnv(dict_obs=False), [slice(1, 2)])
    obs, _ = env.reset(options={"reset_to_env_states": {"env_states": {}}})  # a saved state may be grasping
    assert torch.equal(obs, torch.ones(3, 4))


def test_reset_contact_flags_wraps_every_maniskill_env_of_the_package():
    env = make_maniskill_env(ManiSkillEnvConfig(obs_mode="state", render=False), 1, "cpu")
    try:
        assert isinstance(env, ResetContactFlags)
        assert env.flag_slices == [state_layout("PickCube-v1")["extra/is_grasped"]]
    finally:
        env.close()
    other = _StaleFlagEnv(dict_obs=False)  # a task not known to start ungrasped stays as ManiSkill makes it
    assert reset_contact_flags(other, "PlugCharger-v1", {"extra/is_grasped": slice(1, 2)}) is other
