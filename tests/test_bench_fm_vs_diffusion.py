"""Argument checks and command building of benchmarks/bench_fm_vs_diffusion.py (nothing is trained here)."""

import importlib.util
import re
import sys
from pathlib import Path

import pytest

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_fm_vs_diffusion.py"
_spec = importlib.util.spec_from_file_location("bench_fm_vs_diffusion", _PATH)
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


def _args(tmp_path, *extra):
    return bench.build_parser().parse_args(["--output_dir", str(tmp_path / "out"), "--dataset.root",
                                            str(tmp_path / "data"), *extra])


def _flags(cmd):
    return dict(a.split("=", 1) for a in cmd if a.startswith("--") and "=" in a)


def test_both_policies_train_with_the_same_shared_settings(tmp_path):
    a = _args(tmp_path)
    fm = _flags(bench.train_cmd("flow_matching", a, tmp_path / "fm"))
    df = _flags(bench.train_cmd("diffusion", a, tmp_path / "df"))
    shared = ["--dataset.repo_id", "--dataset.root", "--steps", "--batch_size", "--num_workers", "--seed",
              "--policy.horizon", "--policy.n_obs_steps", "--policy.n_action_steps", "--policy.down_dims",
              "--policy.optimizer_lr", "--policy.scheduler_warmup_steps", "--policy.device"]
    assert {k: fm[k] for k in shared} == {k: df[k] for k in shared}
    assert (fm["--policy.down_dims"] == "[32,64,128]" and fm["--steps"] == "2000"
            and fm["--batch_size"] == "32")
    assert fm["--policy.n_action_steps"] == "4" and fm["--policy.horizon"] == "16"
    assert df["--policy.diffusion_step_embed_dim"] == fm["--policy.time_embed_dim"] == "64"
    assert df["--policy.drop_n_last_frames"] == "0"
    assert '"ENV":"MIN_MAX"' in df["--policy.normalization_mapping"]
    assert not any(k.startswith(("--policy.num_inference_steps", "--policy.noise_scheduler_type"))
                   for k in df)
    assert fm["--policy.type"] == "flow_matching" and df["--policy.type"] == "diffusion"


def test_eval_command_is_the_same_for_both_but_the_checkpoint(tmp_path):
    a = _args(tmp_path)
    fm = _flags(bench.eval_cmd(tmp_path / "a", "FM", a, tmp_path / "e1"))
    df = _flags(bench.eval_cmd(tmp_path / "b", "diffusion", a, tmp_path / "e2"))
    differ = {"--policy.path", "--label", "--output_dir"}
    assert ({k: v for k, v in fm.items() if k not in differ}
            == {k: v for k, v in df.items() if k not in differ})
    assert fm["--env.privileged_state"] == "true" and fm["--seed"] == "100000" and fm["--n_episodes"] == "100"


@pytest.mark.parametrize("extra, message", [
    (["--n_episodes", "99"], "--n_episodes must be >= 100"),
    (["--n_action_steps", "17"], "exceeds --horizon"),
    (["--horizon", "12"], "multiple of 2**len(down_dims)=8"),
    (["--collect_episodes", "5"], "not both"),
    (["--skip", "fm", "--skip", "diffusion"], "nothing to run"),
])
def test_bad_arguments_are_refused_before_anything_runs(tmp_path, extra, message):
    a = _args(tmp_path, *extra)
    with pytest.raises(SystemExit, match=re.escape(message)):
        bench.validate(a)
    assert not (tmp_path / "out").exists()


def test_non_empty_output_dir_and_missing_dataset_are_refused(tmp_path):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "keep.txt").write_text("x")
    with pytest.raises(SystemExit, match="not empty"):
        bench.validate(_args(tmp_path))
    assert (tmp_path / "out" / "keep.txt").read_text() == "x"
    no_data = bench.build_parser().parse_args(["--output_dir", str(tmp_path / "o2")])
    with pytest.raises(SystemExit, match="no dataset"):
        bench.validate(no_data)
    with pytest.raises(SystemExit, match="missing meta/info.json"):
        bench.dataset_features(tmp_path / "nowhere")


def test_state_only_dataset_is_refused_with_the_fix():
    state = {"observation.state": {"shape": [42]}, "action": {"shape": [4]}}
    with pytest.raises(SystemExit, match="privileged_state=True"):
        bench.check_dataset(state)
    bench.check_dataset({**state, "observation.environment_state": {"shape": [42]}})
    bench.check_dataset({**state, "observation.images.base_camera": {"shape": [3, 64, 64]}})


def test_reused_fm_checkpoint_must_match_the_run(tmp_path):
    a = _args(tmp_path)
    cfg = {"type": "flow_matching", "horizon": 16, "n_obs_steps": 2, "n_action_steps": 4,
           "down_dims": [32, 64, 128], "time_embed_dim": 64, "num_inference_steps": 10, "optimizer_lr": 0.001,
           "scheduler_warmup_steps": 100}
    assert bench.fm_mismatches(cfg, a) == []
    bad = bench.fm_mismatches({**cfg, "n_action_steps": 8, "down_dims": [64, 128, 256]}, a)
    assert bad == ["n_action_steps=8 (this run: 4)", "down_dims=[64, 128, 256] (this run: [32, 64, 128])"]
    assert bench.fm_mismatches({**cfg, "type": "diffusion"}, a)[0].startswith("type='diffusion'")
    assert bench.fm_train_mismatches({"steps": 2000, "batch_size": 32, "seed": 0}, a) == []
    assert bench.fm_train_mismatches({"steps": 1000, "batch_size": 32, "seed": 0}, a) == [
        "steps=1000 (this run: 2000)"]


def test_collect_command_records_privileged_state(tmp_path):
    a = bench.build_parser().parse_args(["--output_dir", str(tmp_path / "o"), "--collect_episodes", "3"])
    bench.validate(a)
    a.root = tmp_path / "o" / "data"
    cmd = bench.collect_cmd(a)
    assert cmd[0] == sys.executable and Path(cmd[1]).is_file()
    assert "--env.privileged_state=true" in cmd and "--env.obs_mode=state" in cmd and "--n_episodes=3" in cmd
    # the flags are the collection CLI's
    from lerobot_flowmpc.cli_config import parse_cli
    from lerobot_flowmpc.datasets.cli import CollectConfig

    cfg = parse_cli(CollectConfig, cmd[2:])
    assert (cfg.n_episodes, cfg.env.obs_mode, cfg.env.privileged_state) == (3, "state", True)
    assert cfg.dataset.root == str(a.root)


def test_table_rows():
    ci = {"successes": 41, "n": 100, "ci_low": 0.3187, "ci_high": 0.5080, "rate": 0.41}
    rows = [{"label": "FM", "n_episodes": 100, "anytime": ci, "end": ci, "train_s": None, "train_cpu_s": None,
             "eval_s": 120.0, "eval_cpu_s": 60.0},
            {"label": "diffusion", "n_episodes": 100, "anytime": ci, "end": ci, "train_s": 900.0,
             "train_cpu_s": 600.0, "eval_s": 600.0, "eval_cpu_s": 300.0}]
    lines = bench.table(rows).splitlines()
    assert lines[2] == ("| FM | 100 | 41/100 [0.32, 0.51] | 41/100 [0.32, 0.51] | reused checkpoint | "
                        "2.0 min / 1.0 CPU-min |")
    assert lines[3].endswith("| 15.0 min / 10.0 CPU-min | 10.0 min / 5.0 CPU-min |")
