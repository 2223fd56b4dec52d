"""The generated stand-in object set for PickSingleYCB-v1 (not YCB): ManiSkill's layout, and the whole
pipeline on it (demos, FM, latent world model with H = 3, online, evaluation) at toy size."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_flowmpc.envs.ycb_standin import MARKER, SHAPES, YCB_DIR, main, write_standin_assets


def test_standin_assets_follow_maniskills_ycb_layout(tmp_path, capsys):
    target = write_standin_assets(tmp_path)
    assert target == tmp_path / "data" / YCB_DIR  # ManiSkill reads $MS_ASSET_DIR/data/assets/mani_skill2_ycb
    info = json.loads((target / "info_pick_v0.json").read_text())
    assert sorted(info) == sorted(SHAPES) and len(info) == 5
    half = 0.045 / 2
    assert info["standin_box_45mm"] == {"bbox": {"min": [-half] * 3, "max": [half] * 3}, "scales": [1.0],
                                        "density": 1000}
    cyl = info["standin_cylinder_r2cm_h8cm"]["bbox"]
    assert (cyl["min"][2], cyl["max"][2]) == (-0.04, 0.04) and max(cyl["max"][:2]) == pytest.approx(0.02)
    for model_id in SHAPES:
        assert sorted(p.name for p in (target / "models" / model_id).iterdir()) == ["collision.ply",
                                                                                   "textured.obj"]
    assert json.loads((target / MARKER).read_text())["object_set"] == "standin"
    with pytest.raises(FileExistsError, match="pass another --output_dir"):
        write_standin_assets(tmp_path)
    with pytest.raises(SystemExit) as err:
        main([f"--output_dir={tmp_path}"])
    assert err.value.code == 1 and capsys.readouterr().err.splitlines() == [
        f"error: StandinConfig: output_dir={tmp_path}: it already holds data/{YCB_DIR}; pass a new "
        "--output_dir"]


@pytest.mark.slow
def test_picksingleycb_pipeline_runs_on_the_standin_objects(tmp_path):
    write_standin_assets(tmp_path / "assets")
    out = tmp_path / "demo"
    env = {**os.environ, "MS_ASSET_DIR": str(tmp_path / "assets")}
    cmd = [sys.executable, "-m", "lerobot_flowmpc.demo", "--size.type=toy", "--task=PickSingleYCB-v1",
           "--world_model=latent", "--horizon=3", "--quiet=true", f"--output_dir={out}"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    recorded = json.loads((out / "data" / "meta" / "maniskill_env.json").read_text())
    assert (recorded["env_id"], recorded["object_set"]) == ("PickSingleYCB-v1", "standin")
    cfg = json.loads((out / "flowmpc_online" / "checkpoints" / "last" / "pretrained_model" /
                      "config.json").read_text())
    assert (cfg["world_model"], cfg["horizon"]) == ("latent", 3)
    results = json.loads((out / "results.json").read_text())
    assert results["meta"]["env"]["task"] == "PickSingleYCB-v1"
    assert results["meta"]["env"]["object_set"] == "standin"
    assert "Objects: the generated stand-in set" in (out / "results.md").read_text()
    assert Path(out / "summary.json").is_file()


def test_datasets_on_the_standin_set_are_refused_on_the_real_one(monkeypatch):
    from lerobot_flowmpc.datasets.env_metadata import check_env_matches, env_metadata
    from lerobot_flowmpc.envs import ycb_standin
    from lerobot_flowmpc.envs.configuration_maniskill import ManiSkillEnvConfig

    cfg = ManiSkillEnvConfig(task="PickSingleYCB-v1", obs_mode="state")
    monkeypatch.setattr(ycb_standin, "object_set", lambda task: "standin")
    recorded = env_metadata(cfg, source="collect")
    assert recorded["object_set"] == "standin"
    check_env_matches(recorded, cfg)  # the same set: fine
    monkeypatch.setattr(ycb_standin, "object_set", lambda task: "ycb")
    with pytest.raises(ValueError) as err:
        check_env_matches(recorded, cfg)
    assert str(err.value) == (
        "Env does not match the dataset it is used with: object_set: dataset 'standin' vs env 'ycb' "
        "(MS_ASSET_DIR: the folder holding the stand-in objects or ManiSkill's YCB assets). Fix: set the env "
        "options to the dataset's values or use a dataset recorded in this env.")
    assert "object_set" not in env_metadata(ManiSkillEnvConfig(obs_mode="state"), source="collect")  # cube
