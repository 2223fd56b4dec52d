"""Bad input reaches the user as one line naming the problem and the fix, before any long work: config
values draccus would swallow, a policy that does not fit the env, output folders that cannot be written,
NaN/inf training data or losses (see docs/failure_cases.md for the whole table)."""

from __future__ import annotations

import os
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import draccus
import pytest
import torch
from conftest import ACT, ACTION_DIM, CAM, STATE

from lerobot.configs import FeatureType, PolicyFeature

from lerobot_flowmpc import FlowMPCConfig
from lerobot_flowmpc.compat import reports_errors
from lerobot_flowmpc.envs.configuration_maniskill import ManiSkillEnvConfig
from lerobot_flowmpc.envs.matching import policy_env_mismatch
from lerobot_flowmpc.paths import check_new_output_dir, check_writable_dir, missing_path_message
from lerobot_flowmpc.policies.checks import (
    NonFiniteTrainingError,
    check_checkpoint_fits,
    check_finite_batch,
    check_finite_loss,
    check_reward_range,
)

ARTIFACTS = Path(__file__).parent / "artifacts"
REPO = Path(__file__).parent.parent


# ------------------------------------------------------------------ messages draccus would swallow
@dataclass
class _Bounded:
    value: int = 1

    @reports_errors
    def __post_init__(self):
        if self.value < 0:
            raise ValueError(f"value must be >= 0, got {self.value}: pass --inner.value=0 or more")


@dataclass
class _Outer:
    inner: _Bounded = field(default_factory=_Bounded)


def test_a_post_init_message_reaches_stderr_once_while_draccus_parses(capsys):
    with pytest.raises(draccus.utils.ParsingError, match="Couldn't instantiate"):  # what draccus says
        draccus.parse(_Outer, args=["--inner.value=-3"], exit_on_error=False)
    err = capsys.readouterr().err
    assert err == "error: _Bounded: value must be >= 0, got -3: pass --inner.value=0 or more\n"
    with pytest.raises(ValueError, match="got -3"):  # built in Python: the same error, nothing printed
        _Bounded(value=-3)
    assert capsys.readouterr().err == ""


def test_env_and_policy_configs_report_through_draccus(capsys):
    from lerobot_flowmpc.eval.rollouts import parse_env_config

    with pytest.raises(SystemExit) as info:
        parse_env_config(["--env.task=PickBall-v1"])
    assert info.value.code == 1  # the message is already out, once
    assert capsys.readouterr().err.splitlines() == [
        "error: ManiSkillEnvConfig: Unknown ManiSkill task 'PickBall-v1'; choose one of "
        "['PickCube-v1', 'PickSingleYCB-v1']."
    ]
    for args, message in [
        (["--env.foo=1"], "error: unrecognized arguments: --env.foo=1"),
        (["--env.episode_length=x"], "error: `env.episode_length`: Couldn't parse 'x' into an int (invalid "
         "literal for int() with base 10: 'x')"),
    ]:
        with pytest.raises(SystemExit) as info:
            parse_env_config(args)
        assert info.value.code == message


@pytest.mark.parametrize(
    "bad, message",
    [
        ({"gamma": 2.0}, "FlowMPCConfig: gamma=2.0: must be in (0, 1]; fix --policy.gamma"),
        ({"num_elites": 64, "num_samples": 32},
         "FlowMPCConfig: num_elites=64, num_samples=32: need 1 <= num_elites <= num_samples; "
         "fix --policy.num_elites / --policy.num_samples"),
        ({"mode": "plan"}, "FlowMPCConfig: mode='plan': must be one of ('flowmpc', 'mppi', 'fm_only', "
         "'rerank'); fix --policy.mode"),
        # the planner's own rules (planner.planner_rules), as PlannerConfig checks them
        ({"temperature": 0.0}, "FlowMPCConfig: temperature=0.0: must be > 0; fix --policy.temperature"),
        ({"min_std": 0.5, "max_std": 0.1}, "FlowMPCConfig: min_std=0.5, max_std=0.1: need 0 < min_std <= "
         "max_std; fix --policy.min_std / --policy.max_std"),
    ],
)
def test_flowmpc_config_errors_name_the_fields_their_values_and_the_flags(bad, message):
    with pytest.raises(ValueError) as info:
        FlowMPCConfig(device="cpu", **bad)
    assert str(info.value) == message


def test_a_missing_fm_checkpoint_is_named_as_a_missing_folder(tmp_path):
    with pytest.raises(ValueError) as info:
        FlowMPCConfig(device="cpu", fm_policy_path=str(tmp_path / "nope"))
    assert f"'{tmp_path / 'nope'}' is not a local folder)" in str(info.value)
    assert "checkpoints/last/pretrained_model" in str(info.value)
    assert missing_path_message("user/model", "folder") == (
        "'user/model' is not a local folder and no Hub repo of that id could be read"
    )
    assert missing_path_message(tmp_path, "folder") is None


# ------------------------------------------------------------------------------ policy vs env
def _features(state=None, camera=None, env_state=None, action=4):
    inputs = {}
    if state:
        inputs[STATE] = PolicyFeature(FeatureType.STATE, (state,))
    if camera:
        inputs[CAM] = PolicyFeature(FeatureType.VISUAL, (3, *camera))
    if env_state:
        inputs["observation.environment_state"] = PolicyFeature(FeatureType.ENV, (env_state,))
    return inputs, {ACT: PolicyFeature(FeatureType.ACTION, (action,))}


def _env(**kw) -> ManiSkillEnvConfig:
    return ManiSkillEnvConfig(sim_backend="cpu", render=False, **kw)


def test_policy_env_mismatch_names_the_flag_that_fixes_it():
    rgb_policy = _features(state=29, camera=(128, 128))
    state_policy = _features(state=42)
    assert policy_env_mismatch(*rgb_policy, _env(obs_mode="rgb")) is None
    assert policy_env_mismatch(*state_policy, _env(obs_mode="state")) is None
    assert policy_env_mismatch(*rgb_policy, _env(obs_mode="state")) == (
        "the policy reads 'observation.state' of shape (29,) but the env (obs_mode='state') gives (42,): "
        "pass --env.obs_mode=rgb"
    )
    assert policy_env_mismatch(*state_policy, _env(obs_mode="rgb")) == (
        "the policy reads 'observation.state' of shape (42,) but the env (obs_mode='rgb') gives (29,): "
        "pass --env.obs_mode=state"
    )
    assert policy_env_mismatch(*_features(camera=(64, 96)), _env(obs_mode="rgb")) == (
        "the policy reads 'observation.images.base_camera' of shape (3, 64, 96) but the env "
        "(obs_mode='rgb') gives (3, 128, 128): pass --env.camera_height=64 --env.camera_width=96"
    )
    assert policy_env_mismatch(*_features(camera=(128, 128)), _env(obs_mode="state")).endswith(
        "does not produce it (it gives ['observation.state']): pass --env.obs_mode=rgb"
    )
    assert policy_env_mismatch(*_features(state=42, env_state=42), _env(obs_mode="state")).endswith(
        "pass --env.privileged_state=true"
    )
    assert policy_env_mismatch(*state_policy, _env(obs_mode="state", control_mode="pd_ee_delta_pose")) == (
        "the policy outputs actions of shape (4,) but the env (control_mode='pd_ee_delta_pose') takes (7,): "
        "pass --env.control_mode=pd_ee_delta_pos"
    )


def test_flowmpc_eval_stops_before_any_episode_when_the_policy_does_not_fit(tmp_path):
    from lerobot_flowmpc.eval.cli import main

    out = tmp_path / "eval"
    with pytest.raises(SystemExit) as info:  # the golden FM reads a 5-D state and 12x12 frames
        main([f"--policy.path={ARTIFACTS / 'flow_matching'}", "--label=fm", "--env.obs_mode=state",
              f"--output_dir={out}", "--n_episodes=1"])
    assert str(info.value).startswith(f"fm ({ARTIFACTS / 'flow_matching'}) does not fit the env: the policy "
                                      "reads 'observation.state' of shape (5,)")
    assert not out.exists()


def test_lerobot_eval_on_another_control_mode_fails_at_load_naming_it():
    from lerobot_flowmpc.policies.flow_matching.modeling_flow_matching import FlowMatchingPolicy

    saved = FlowMatchingPolicy.from_pretrained(ARTIFACTS / "flow_matching").config
    other = FlowMatchingPolicy.from_pretrained(ARTIFACTS / "flow_matching").config
    check_checkpoint_fits(ARTIFACTS / "flow_matching", saved)  # its own config fits
    other.output_features = {ACT: PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))}  # as lerobot-eval sets it
    with pytest.raises(ValueError) as info:
        FlowMatchingPolicy.from_pretrained(ARTIFACTS / "flow_matching", config=other)
    assert str(info.value) == (
        f"the checkpoint '{ARTIFACTS / 'flow_matching'}' was trained with 'action' of shape (3,) "
        "but this run gives (4,) (from the env or dataset): use the settings it was trained with "
        "(its training data's action space)"
    )


# ---------------------------------------------------------------------------------- output folders
def test_output_folders_are_checked_before_the_work(tmp_path, monkeypatch):
    assert check_new_output_dir(tmp_path / "a" / "b") == tmp_path / "a" / "b"
    assert not (tmp_path / "a").exists()  # checks create nothing
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("kept")
    with pytest.raises(SystemExit, match="exists and is not empty: pass a new --output_dir"):
        check_new_output_dir(tmp_path / "full")
    (tmp_path / "file").write_text("")
    with pytest.raises(SystemExit, match="is a file, not a folder"):
        check_new_output_dir(tmp_path / "file" / "sub")
    # root may write anywhere
    monkeypatch.setattr("lerobot_flowmpc.paths.os.access", lambda path, mode: False)
    with pytest.raises(SystemExit) as info:
        check_new_output_dir(tmp_path / "new", flag="--output_dir")
    assert str(info.value) == (
        f"--output_dir={tmp_path / 'new'}: cannot write in {tmp_path} (permission denied): pass a writable "
        "--output_dir"
    )
    with pytest.raises(SystemExit, match=r"full: cannot write in it \(permission denied\)"):
        check_writable_dir(tmp_path / "full")  # an online run's existing folder
    assert (tmp_path / "full" / "x").read_text() == "kept"


# ---------------------------------------------------------------------------- NaN/inf training data
def test_a_non_finite_batch_names_its_dataset_episodes():
    batch = {STATE: torch.zeros(3, 2, 5), ACT: torch.zeros(3, 4, 3), "episode_index": torch.tensor([0, 5, 7]),
             "index": torch.tensor([10, 260, 371])}
    check_finite_batch(batch, "flow_matching")
    batch[ACT][1, 2, 0] = float("nan")
    batch[ACT][2, 0, 1] = float("inf")
    with pytest.raises(NonFiniteTrainingError) as info:
        check_finite_batch(batch, "flow_matching")
    assert str(info.value).startswith(
        "flow_matching: the training batch's 'action' holds NaN/inf "
        "(episodes [5, 7] dataset frames [260, 371])"
    )
    with pytest.raises(NonFiniteTrainingError, match=r"'action' holds NaN/inf \(episodes \[5, 7\]"):
        check_finite_loss(torch.tensor(float("nan")), batch, "flow_matching")  # the data is blamed first
    clean = {STATE: torch.zeros(2, 5)}
    with pytest.raises(NonFiniteTrainingError,
                       match="became nan on finite inputs .* no checkpoint holds NaN"):
        check_finite_loss(torch.tensor([0.5, float("nan")]), clean, "flowmpc")


def test_training_on_nan_actions_stops_before_the_optimizer_step(tmp_path):
    from lerobot_flowmpc.policies.flow_matching.modeling_flow_matching import FlowMatchingPolicy

    ckpt = shutil.copytree(ARTIFACTS / "flow_matching", tmp_path / "fm")
    policy = FlowMatchingPolicy.from_pretrained(ckpt)
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    cfg = policy.config
    batch = {STATE: torch.zeros(2, cfg.n_obs_steps, 5), CAM: torch.zeros(2, cfg.n_obs_steps, 3, 12, 12),
             ACT: torch.zeros(2, cfg.horizon, 3), "episode_index": torch.tensor([4, 9])}
    policy.forward(batch)  # finite: fine
    batch[ACT][0, 0, 0] = float("nan")
    with pytest.raises(NonFiniteTrainingError, match=r"episodes \[4\]"):
        policy.forward(batch)
    assert all(torch.equal(before[k], v) for k, v in policy.state_dict().items())


# -------------------------------------------------------------------------------------------- seeds
def test_online_evaluation_seeds_may_not_overlap_the_collection_seeds():
    from lerobot.configs.default import DatasetConfig

    from lerobot_flowmpc.online.config import OnlineTrainConfig

    def cfg(**kw):
        return OnlineTrainConfig(dataset=DatasetConfig(repo_id="local/x"), online_steps=8000, n_envs=10, **kw)

    assert cfg(seed=10_000).collection_seeds() == (10_000, 10_159)  # 16 batches of 10 episodes of 50 steps
    assert cfg(seed=10_000).seed_overlap() is None
    with pytest.raises(ValueError) as info:
        cfg(seed=99_990)
    assert str(info.value) == (
        "evaluation seeds 100000-100009 overlap the collection seeds 99990-100149, so the run would be "
        "evaluated on its own training episodes: pass --eval.seed=100150 or more (or a --seed above 100009)"
    )
    assert cfg(seed=99_990, eval_freq=-1).seed_overlap() is None  # no evaluation, nothing to leak into


def _nan_dataset(root: Path):
    """Two toy episodes of 10 frames; every action of episode 1 is NaN."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {STATE: {"dtype": "float32", "shape": (5,), "names": None},
                ACT: {"dtype": "float32", "shape": (ACTION_DIM,), "names": None}}
    ds = LeRobotDataset.create(repo_id="local/nan", fps=20, features=features, root=root, use_videos=False)
    for episode in range(2):
        for t in range(10):
            action = torch.full((ACTION_DIM,), float("nan") if episode == 1 else 0.1 * t)
            ds.add_frame({STATE: torch.full((5,), 0.1 * t), ACT: action, "task": "toy"})
        ds.save_episode()
    ds.finalize()
    return ds


NAN_DATASET_ERROR = (
    "flow_matching: the dataset local/nan at {root} holds NaN/inf in ['action'] (episodes [1]), so its "
    "normalization statistics are NaN: re-create the dataset without them (the project's converter and "
    "collector refuse such values)"
)


def test_a_policy_built_on_a_dataset_with_nan_actions_names_the_episode(tmp_path):
    from conftest import fm_config

    from lerobot.policies import make_policy

    ds = _nan_dataset(tmp_path / "nan_ds")
    with pytest.raises(ValueError) as info:
        make_policy(fm_config(), ds_meta=ds.meta)
    assert str(info.value) == NAN_DATASET_ERROR.format(root=tmp_path / "nan_ds")


def test_a_world_model_on_rewards_outside_0_1_names_the_reward_modes_it_can_learn():
    """ManiSkill's "dense" PickCube reward reaches 5; the reward head is a BCE on a probability."""
    from types import SimpleNamespace

    from lerobot_flowmpc.policies.flowmpc.modeling_flowmpc import FlowMPCPolicy

    cfg = FlowMPCConfig.from_pretrained(ARTIFACTS / "flowmpc")
    features = {k: {} for k in (STATE, ACT, "next.reward", "next.done")}

    def meta(low, high):
        stats = {"next.reward": {"min": [low], "max": [high], "mean": [0.5], "std": [0.1]}}
        return SimpleNamespace(features=features, stats=stats, repo_id="local/dense", root="data")

    with pytest.raises(ValueError) as info:
        FlowMPCPolicy(cfg, dataset_meta=meta(0.0, 5.0))  # before any weight is loaded
    assert str(info.value) == (
        "flowmpc: the dataset local/dense has next.reward in [0, 5], but the world model's reward head "
        "(BCE) needs rewards in [0, 1]: record it with --env.reward_mode=sparse or "
        "--env.reward_mode=normalized_dense"
    )
    with pytest.raises(ValueError, match=r"next.reward in \[-0.5, 1\]"):
        check_reward_range(meta(-0.5, 1.0), "flowmpc")
    for low, high in ((0.0, 1.0), (0.03, 0.71)):  # binary and normalized_dense rewards pass
        check_reward_range(meta(low, high), "flowmpc")


@pytest.mark.slow
def test_lerobot_train_on_nan_actions_stops_naming_the_episode_and_saves_nothing(tmp_path):
    """Real `lerobot-train`: episode 1's actions are NaN; the run stops before its first step, no
    checkpoint."""
    from test_flow_matching_train import TINY_POLICY, run

    root = tmp_path / "nan_ds"
    _nan_dataset(root)
    out = tmp_path / "train"
    proc = run("lerobot.scripts.lerobot_train", *TINY_POLICY, "--dataset.repo_id=local/nan",
               f"--dataset.root={root}", f"--output_dir={out}", "--steps=5", "--save_freq=5",
               "--batch_size=8", "--num_workers=0", "--wandb.enable=false")
    assert proc.returncode != 0
    assert f"ValueError: {NAN_DATASET_ERROR.format(root=root)}" in proc.stderr.splitlines()
    assert not (out / "checkpoints").exists()


def test_planning_on_an_observation_without_the_camera_names_what_is_missing():
    from lerobot_flowmpc.policies.flowmpc.modeling_flowmpc import FlowMPCPolicy

    policy = FlowMPCPolicy.from_pretrained(ARTIFACTS / "flowmpc")  # its FM reads a state and a camera
    policy.reset()
    with pytest.raises(ValueError) as info:  # what lerobot-eval on a state-only env hands it
        policy.select_action({STATE: torch.zeros(1, 5)})
    assert str(info.value).startswith(
        "flowmpc: the observation lacks ['observation.images.base_camera'] that the policy reads (it "
        "has ['observation.state']): evaluate on an env that gives them"
    )


def test_setup_on_a_disk_without_room_for_the_venv_stops_before_writing(tmp_path):
    venv = tmp_path / "new" / ".venv"  # a folder that does not exist yet: setup.sh must not create it
    env = {**os.environ, "VENV": str(venv), "SETUP_MIN_FREE_GIB": "1000000"}
    proc = subprocess.run(["bash", "setup.sh"], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode != 0
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("setup: only ")
    assert last.endswith(f" GiB free under {tmp_path}, the venv needs about 1000000 GiB; "
                         "free disk space or set VENV=/a/larger/disk/venv")
    assert not (tmp_path / "new").exists()
