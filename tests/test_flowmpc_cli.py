"""Real lerobot-train (offline world-model training) and lerobot-eval (maniskill env) runs of FlowMPC."""

import json
import os
import shutil
import subprocess
import sys
import time

import pytest

from lerobot_flowmpc.envs.configuration_maniskill import ManiSkillEnvConfig


def _run(args, cwd):
    env = dict(os.environ, OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1", WANDB_MODE="disabled")
    t0 = time.time()
    proc = subprocess.run(
        [sys.executable, "-m", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=600
    )
    print(f"{args[0]}: {time.time() - t0:.1f} s")
    assert proc.returncode == 0, f"{args[0]} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    return proc.stdout + proc.stderr


@pytest.mark.slow
def test_lerobot_train_then_lerobot_eval(tmp_path, tiny_dataset, fm_checkpoint):
    state_dim = ManiSkillEnvConfig(obs_mode="state").agent_pos_dim  # PickCube-v1 obs_mode="state"
    ds = tiny_dataset(state_dim=state_dim)
    fm_dir = shutil.copytree(fm_checkpoint(dataset=ds), tmp_path / "fm")  # deleted below
    out = tmp_path / "train"
    _run(
        [
            "lerobot.scripts.lerobot_train",
            "--policy.type=flowmpc",
            f"--policy.fm_policy_path={fm_dir}",
            "--policy.world_model=latent",
            "--policy.horizon=2",
            "--policy.hidden_dim=32",
            "--policy.num_layers=1",
            "--policy.latent_dim=16",
            "--policy.num_q=2",
            "--policy.num_samples=32",
            "--policy.num_fm_samples=4",
            "--policy.num_elites=8",
            "--policy.iterations=2",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            f"--dataset.repo_id={ds.repo_id}",
            f"--dataset.root={ds.root}",
            "--steps=3",
            "--batch_size=4",
            "--num_workers=0",
            "--save_freq=3",
            "--log_freq=1",
            f"--output_dir={out}",
        ],
        cwd=tmp_path,
    )
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    cfg = json.loads((ckpt / "config.json").read_text())
    assert cfg["type"] == "flowmpc" and cfg["fm_config"]["type"] == "flow_matching"
    assert {"model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"} <= {
        p.name for p in ckpt.iterdir()
    }
    shutil.rmtree(fm_dir)  # evaluation must work from the FlowMPC checkpoint alone

    _run(
        [
            "lerobot.scripts.lerobot_eval",
            f"--policy.path={ckpt}",
            "--policy.device=cpu",
            "--env.type=maniskill",
            "--env.obs_mode=state",
            "--env.render=false",
            "--env.episode_length=3",
            "--eval.n_episodes=1",
            "--eval.batch_size=1",
            f"--output_dir={tmp_path / 'eval'}",
        ],
        cwd=tmp_path,
    )
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    # 3-step episodes cannot lift the cube (the scripted expert needs 9 steps or more): no success, no reward
    metrics = info["per_task"][0]["metrics"]
    assert (metrics["successes"], metrics["sum_rewards"]) == ([False], [0.0])
    assert (info["overall"]["n_episodes"], info["overall"]["pc_success"]) == (1, 0.0)


def test_flowmpc_eval_help_shows_every_default(capsys):
    from lerobot_flowmpc.eval.cli import main

    with pytest.raises(SystemExit) as info:
        main(["--help"])  # the default env type's fields are listed
    assert info.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    for shown in ("--n_episodes int Episodes per checkpoint. (default: 50)",
                  "--batch_size int Parallel envs per rollout. (default: 1)",
                  "online (10000+) seeds. (default: 100000)", "Policy device; None: the checkpoint's.",
                  "None: outputs/eval/<date>/<time>_flowmpc_eval.", "--policy.path list[str]",
                  "--env.task [str]", "--config_path str"):
        assert shown in text, shown
