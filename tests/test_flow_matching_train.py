"""End-to-end: real lerobot-train / lerobot-eval subprocess runs of the flow_matching policy on CPU."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from safetensors.torch import load_file

from lerobot_flowmpc.datasets.collect import collect_demos
from lerobot_flowmpc.envs.configuration_maniskill import ManiSkillEnvConfig

REPO_ROOT = Path(__file__).resolve().parents[1]
IMG = 32
TINY_POLICY = [
    "--policy.type=flow_matching",
    "--policy.push_to_hub=false",
    "--policy.device=cpu",
    "--policy.horizon=8",
    "--policy.n_action_steps=4",
    "--policy.down_dims=[16,32]",
    "--policy.time_embed_dim=16",
    "--policy.vision_backbone=small_conv",
    "--policy.small_conv_channels=[8,8]",
    "--policy.spatial_softmax_num_keypoints=4",
    "--policy.crop_shape=[28,28]",
]


def collect(root: Path, obs_mode: str, episodes: int = 2, length: int = 8, privileged: bool = False) -> None:
    """Tiny PickCube dataset recorded by the project's collection code (scripted expert)."""
    env_cfg = ManiSkillEnvConfig(
        obs_mode=obs_mode, camera_width=IMG, camera_height=IMG, episode_length=length, sim_backend="cpu",
        privileged_state=privileged,
    )
    collect_demos(env_cfg, root, episodes, repo_id="local/fm_tiny", expert="scripted", seed=0, progress=False)


def run(module: str, *args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    proc = subprocess.run(
        [sys.executable, "-m", module, *args], cwd=REPO_ROOT, env=env, capture_output=True, text=True,
        timeout=600,
    )
    return proc


def check(proc: subprocess.CompletedProcess) -> None:
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]


def train(root: Path, out: Path, steps: int, *extra: str) -> subprocess.CompletedProcess:
    return run(
        "lerobot.scripts.lerobot_train", *TINY_POLICY, "--dataset.repo_id=local/fm_tiny",
        f"--dataset.root={root}", f"--output_dir={out}", f"--steps={steps}", f"--save_freq={steps}",
        "--batch_size=4", "--num_workers=0", "--log_freq=1", "--wandb.enable=false", *extra,
    )


def evaluate(ckpt: Path, out: Path, obs_mode: str) -> dict:
    proc = run(
        "lerobot.scripts.lerobot_eval", f"--policy.path={ckpt}", "--policy.device=cpu",
        "--env.type=maniskill", f"--env.obs_mode={obs_mode}", f"--env.camera_width={IMG}",
        f"--env.camera_height={IMG}", "--env.episode_length=5", "--env.sim_backend=cpu", "--env.render=false",
        "--eval.n_episodes=1", "--eval.batch_size=1", f"--output_dir={out}",
    )
    check(proc)
    return json.loads((out / "eval_info.json").read_text())


def training_step(out: Path) -> int:
    state = out / "checkpoints" / "last" / "training_state" / "training_step.json"
    return json.loads(state.read_text())["step"]


def ema_updates(ckpt: Path) -> int | None:
    """The EMA's update count saved in a checkpoint; None without an EMA."""
    weights = load_file(ckpt / "model.safetensors")
    return int(weights["ema.num_updates"]) if "ema.num_updates" in weights else None


@pytest.mark.slow
@pytest.mark.parametrize("obs_mode", ["state", "rgb"])
def test_lerobot_train_resume_and_eval(tmp_path, obs_mode):
    with_camera = obs_mode == "rgb"
    root = tmp_path / "data"
    collect(root, obs_mode)
    out = tmp_path / "train"
    ema = ["--policy.ema_decay=0.5"] if obs_mode == "state" else []  # the EMA path once, without cameras
    proc = train(root, out, 2, *ema)
    check(proc)
    # one log row per step; the policy's fm_loss (its info dict) is the loss lerobot-train optimised
    rows = re.findall(r" step:(\d+) .* loss:(\S+) .* fm_loss:(\S+)", proc.stdout + proc.stderr)
    assert [int(step) for step, _, _ in rows] == [1, 2] and all(loss == fm for _, loss, fm in rows), rows
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((ckpt / "config.json").read_text())
    assert config["type"] == "flow_matching"
    assert ("observation.images.base_camera" in config["input_features"]) == with_camera
    assert training_step(out) == 2
    assert ema_updates(ckpt) == (2 if ema else None)  # lerobot-train called policy.update() after each step

    if obs_mode == "state":  # resume once (the code path does not depend on the cameras)
        proc = run(
            "lerobot.scripts.lerobot_train", "--resume=true",
            f"--config_path={ckpt / 'train_config.json'}", "--steps=3", "--save_freq=3",
        )
        check(proc)
        assert training_step(out) == 3
        assert ema_updates(out / "checkpoints" / "000003" / "pretrained_model") == 3  # the warm-up goes on
        assert (out / "checkpoints" / "000003" / "pretrained_model" / "model.safetensors").is_file()

    info = evaluate(ckpt, tmp_path / "eval", obs_mode)
    # 5-step episodes are too short to lift the cube (the scripted expert needs 9 steps or more): no success,
    # and the sparse reward (1 on success steps only) sums to 0
    metrics = info["per_task"][0]["metrics"]
    assert (metrics["successes"], metrics["sum_rewards"]) == ([False], [0.0])
    assert (info["overall"]["n_episodes"], info["overall"]["pc_success"]) == (1, 0.0)


@pytest.mark.slow
def test_the_auxiliary_loss_trains_on_the_privileged_state_and_evaluates_without_it(tmp_path):
    root = tmp_path / "data"
    collect(root, "rgb", privileged=True)
    out = tmp_path / "train"
    proc = train(root, out, 2, "--policy.aux_env_state_coef=0.5")
    check(proc)
    rows = re.findall(r" step:\d+ .* loss:(\S+) .* fm_loss:(\S+) aux_loss:(\S+)", proc.stdout + proc.stderr)
    assert len(rows) == 2, rows  # the logged loss is the FM's plus half the head's (3 decimals each)
    assert all(abs(float(loss) - float(fm) - 0.5 * float(aux)) <= 2e-3 for loss, fm, aux in rows), rows
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((ckpt / "config.json").read_text())
    assert config["aux_env_state_dim"] == 42  # PickCube's flat privileged state
    assert set(config["input_features"]) == {"observation.state", "observation.images.base_camera"}
    info = evaluate(ckpt, tmp_path / "eval", "rgb")  # an env without the privileged state
    assert info["overall"]["n_episodes"] == 1


def test_feature_mismatch_fails_before_training(tmp_path):
    """What lerobot-train does before its first update: make_policy on the dataset metadata."""
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy

    from lerobot_flowmpc.datasets.features import lerobot_features
    from lerobot_flowmpc.policies.flow_matching.configuration_flow_matching import FlowMatchingConfig

    env_cfg = ManiSkillEnvConfig(obs_mode="rgb", camera_width=IMG, camera_height=IMG)
    features = lerobot_features(env_cfg)
    meta = LeRobotDatasetMetadata.create("local/fm_tiny", fps=20, features=features, root=tmp_path / "a")
    with pytest.raises(ValueError, match="Camera mismatch.*hand_camera.*base_camera"):
        make_policy(FlowMatchingConfig(device="cpu", camera_names=["hand_camera"]), ds_meta=meta)
    ok = FlowMatchingConfig(device="cpu", camera_names=["base_camera"], down_dims=(16, 32))
    assert make_policy(ok, ds_meta=meta).image_keys == ["observation.images.base_camera"]
    cases = (("action", "needs an 'action' feature"), ("observation.state", "observation.state"))
    for missing, message in cases:
        feats = {k: v for k, v in features.items() if k != missing}
        meta = LeRobotDatasetMetadata.create("local/fm_tiny", fps=20, features=feats, root=tmp_path / missing)
        with pytest.raises(ValueError, match=message):
            make_policy(FlowMatchingConfig(device="cpu", down_dims=(16, 32)), ds_meta=meta)
