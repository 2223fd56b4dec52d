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
    assert (cfg.env.obs_mode, cfg.env.control_mode, cfg.env.episode_length) == ("state", "pd_ee_delta_pose", 20)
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
