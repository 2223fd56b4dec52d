"""Plugin discovery and CLI parsing of `--env.type=maniskill`."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import draccus
import pytest

REPO = Path(__file__).resolve().parents[1]


def _env_with_repo_first() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def test_register_third_party_plugins_makes_maniskill_known():
    code = (
        "import json, sys\n"
        "from lerobot.envs.configs import EnvConfig\n"
        "before = 'maniskill' in EnvConfig.get_known_choices()\n"
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "register_third_party_plugins()\n"
        "cls = EnvConfig.get_choice_class('maniskill')\n"
        "print(json.dumps({'before': before, 'module': cls.__module__,\n"
        "                  'file': sys.modules[cls.__module__].__file__}))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, env=_env_with_repo_first(), capture_output=True, text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["before"] is False  # only discovery registered it
    assert res["module"] == "lerobot_flowmpc.envs.configuration_maniskill"
    assert Path(res["file"]).resolve().is_relative_to(REPO)


def test_eval_cli_parses_env_type_maniskill():
    from lerobot.configs.eval import EvalPipelineConfig

    import lerobot_flowmpc  # noqa: F401
    from lerobot_flowmpc.envs.configuration_maniskill import ManiSkillEnvConfig

    cfg = draccus.parse(
        EvalPipelineConfig,
        args=["--env.type=maniskill", "--env.obs_mode=state", "--env.privileged_state=true",
              "--env.control_mode=pd_ee_delta_pose", "--env.episode_length=20", "--output_dir=unused"],
    )
    assert isinstance(cfg.env, ManiSkillEnvConfig)
    parsed = (cfg.env.obs_mode, cfg.env.control_mode, cfg.env.episode_length)
    assert parsed == ("state", "pd_ee_delta_pose", 20)
    assert cfg.env.privileged_state is True
    assert cfg.env.features["action"].shape == (7,)
    assert cfg.env.features["agent_pos"].shape == (42,)
    assert cfg.env.features["environment_state"].shape == (42,)


def test_eval_cli_rejects_unknown_task_with_clear_error():
    from lerobot.configs.eval import EvalPipelineConfig

    import lerobot_flowmpc  # noqa: F401

    # draccus wraps the config's ValueError; the user sees it as the cause in the traceback.
    with pytest.raises(draccus.utils.ParsingError) as err:
        draccus.parse(EvalPipelineConfig, args=["--env.type=maniskill", "--env.task=Bogus-v1"])
    assert isinstance(err.value.__cause__, ValueError)
    assert "Unknown ManiSkill task 'Bogus-v1'" in str(err.value.__cause__)
    assert "PickCube-v1" in str(err.value.__cause__)


@pytest.mark.slow
def test_lerobot_eval_runs_maniskill_end_to_end(tmp_path):
    """Real `lerobot-eval` subprocess: a saved test policy, 2 short maniskill episodes, eval_info.json."""
    sys.path.insert(0, str(Path(__file__).parent))
    from lerobot.configs import FeatureType
    from lerobot.envs.utils import env_to_policy_features

    from eval_test_policy.configuration_linear_test import LinearTestConfig
    from eval_test_policy.modeling_linear_test import LinearTestPolicy
    from eval_test_policy.processor_linear_test import make_linear_test_pre_post_processors
    from lerobot_flowmpc.envs.configuration_maniskill import ManiSkillEnvConfig

    env_args = dict(camera_width=32, camera_height=32, render_size=64, episode_length=8)
    features = env_to_policy_features(ManiSkillEnvConfig(**env_args))
    config = LinearTestConfig(
        device="cpu",
        input_features={k: v for k, v in features.items() if v.type is not FeatureType.ACTION},
        output_features={"action": features["action"]},
    )
    policy = LinearTestPolicy(config)
    policy_dir = tmp_path / "pretrained_model"
    policy.save_pretrained(policy_dir)
    for pipeline in make_linear_test_pre_post_processors(config):
        pipeline.save_pretrained(policy_dir)

    env = _env_with_repo_first()
    env["PYTHONPATH"] = os.pathsep.join([env["PYTHONPATH"], str(Path(__file__).parent)])
    out_dir = tmp_path / "eval"
    # lerobot 0.6.1 forwards `--policy.discover_packages_path` into the saved config's overrides when
    # `--policy.path` is given (and rejects it), so the test-policy plugin is loaded through the env prefix.
    cmd = [sys.executable, "-m", "lerobot.scripts.lerobot_eval", f"--policy.path={policy_dir}",
           "--env.discover_packages_path=eval_test_policy", "--env.type=maniskill",
           *[f"--env.{k}={v}" for k, v in env_args.items()], "--env.sim_backend=cpu",
           "--eval.n_episodes=2", "--eval.batch_size=2", "--eval.use_async_envs=false", "--seed=1000",
           f"--output_dir={out_dir}"]
    res = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-4000:]
    info = json.loads((out_dir / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2, info["overall"]
    task = info["per_task"][0]
    assert task["task_group"] == "maniskill"
    # 8-step episodes are too short to lift the cube (the scripted expert needs 9 steps or more): no success,
    # and the sparse reward (1 on success steps only) sums to 0
    assert (task["metrics"]["successes"], task["metrics"]["sum_rewards"]) == ([False, False], [0.0, 0.0])
    assert info["overall"]["pc_success"] == 0.0
    videos = info["overall"]["video_paths"]  # rendered through the env's render() (render camera)
    assert len(videos) == 2 and all(Path(v).stat().st_size > 0 for v in videos), videos
