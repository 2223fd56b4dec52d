"""Option checks and command building of benchmarks/bench_fm_vs_diffusion.py (nothing is trained here)."""

import json
import sys
from pathlib import Path

import pytest
from conftest import load_benchmark

from lerobot_flowmpc.cli_config import parse_cli

bench = load_benchmark("bench_fm_vs_diffusion.py")


def _args(tmp_path, *extra):
    return parse_cli(bench.FmVsDiffusionConfig, [f"--output_dir={tmp_path / 'out'}",
                                                 f"--dataset.root={tmp_path / 'data'}", *extra])


def _refused(argv, capsys) -> str:
    """The one stderr line with which `main` refuses `argv` (exit status 1)."""
    with pytest.raises(SystemExit) as err:
        bench.main(argv)
    assert err.value.code == 1
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1
    return lines[0]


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


def test_options_parse_with_their_defaults(tmp_path):
    a = _args(tmp_path, "--skip=[diffusion]", "--down_dims=[16,32]", "--horizon=8", "--lr=3e-4")
    assert (a.output_dir, a.dataset.root, a.dataset.repo_id) == (tmp_path / "out", tmp_path / "data",
                                                                 "local/pickcube_state_priv")
    assert (a.skip, a.down_dims, a.horizon, a.lr) == (["diffusion"], (16, 32), 8, 3e-4)
    d = _args(tmp_path)
    assert (d.skip, d.down_dims, d.steps, d.batch_size, d.n_episodes, d.eval_seed, d.fm_checkpoint) == (
        [], (32, 64, 128), 2000, 32, 100, 100_000, None)
    assert list(bench.summary_args(d)) == [
        "output_dir", "repo_id", "root", "collect_episodes", "collect_seed", "fm_checkpoint", "skip", "steps",
        "batch_size", "lr", "warmup", "seed", "num_workers", "horizon", "n_obs_steps", "n_action_steps",
        "down_dims", "time_embed_dim", "fm_inference_steps", "episode_length", "n_episodes",
        "eval_batch_size", "eval_seed"]
    assert bench.summary_args(d)["root"] == str(tmp_path / "data")
    assert bench.summary_args(d)["down_dims"] == "(32, 64, 128)"


@pytest.mark.parametrize("extra, message", [
    (["--n_episodes=99"], "n_episodes=99: the benchmark needs >= 100 episodes per policy; fix --n_episodes"),
    (["--steps=0"], "steps=0: must be >= 1; fix --steps"),
    (["--n_action_steps=17"], "n_action_steps=17: exceeds horizon=16; fix --n_action_steps or --horizon"),
    (["--horizon=12"], "horizon=12: must be a multiple of 2**len(down_dims)=8; fix --horizon or --down_dims"),
    (["--collect_episodes=-1"], "collect_episodes=-1: must be >= 0; fix --collect_episodes"),
    (["--collect_episodes=5"], "dataset.root={data} and collect_episodes=5: pass either --dataset.root "
     "(existing dataset) or --collect_episodes (record one), not both"),
    (["--skip=[fm,diffusion]"], "skip=['fm', 'diffusion']: leaves nothing to run; fix --skip"),
    (["--skip=[dp]"], "skip=['dp']: 'dp' is not one of ('fm', 'diffusion'); fix --skip"),
    (["--skip=[fm]", "--fm_checkpoint={data}"], "fm_checkpoint={data} with skip=['fm']: they contradict each "
     "other; drop --fm_checkpoint or fm from --skip"),
    (["--fm_checkpoint={data}"], "fm_checkpoint={data}: has no config.json; pass a pretrained_model folder "
     "to --fm_checkpoint"),
])
def test_bad_arguments_are_refused_before_anything_runs(tmp_path, capsys, extra, message):
    data = tmp_path / "data"
    argv = [f"--output_dir={tmp_path / 'out'}", f"--dataset.root={data}",
            *(e.format(data=data) for e in extra)]
    assert _refused(argv, capsys) == f"error: FmVsDiffusionConfig: {message.format(data=data)}"
    assert not (tmp_path / "out").exists()


def test_non_empty_output_dir_and_missing_dataset_are_refused(tmp_path, capsys):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "keep.txt").write_text("x")
    out = tmp_path / "out"
    assert _refused([f"--output_dir={out}", f"--dataset.root={tmp_path / 'data'}"], capsys) == (
        f"error: FmVsDiffusionConfig: output_dir={out}: exists and is not empty; pass a new --output_dir")
    assert (tmp_path / "out" / "keep.txt").read_text() == "x"
    assert _refused([f"--output_dir={tmp_path / 'o2'}"], capsys) == (
        "error: FmVsDiffusionConfig: no dataset: pass --dataset.root=<dataset> or --collect_episodes=N")
    assert _refused([f"--dataset.root={tmp_path / 'data'}"], capsys) == (
        "error: FmVsDiffusionConfig: no output folder: pass --output_dir=<new or empty folder>")
    assert not (tmp_path / "o2").exists()
    with pytest.raises(SystemExit, match="missing meta/info.json"):
        bench.dataset_features(tmp_path / "nowhere")


def test_state_only_dataset_is_refused_with_the_fix():
    state = {"observation.state": {"shape": [42]}, "action": {"shape": [4]}}
    with pytest.raises(SystemExit, match="privileged_state=True"):
        bench.check_dataset(state)
    bench.check_dataset({**state, "observation.environment_state": {"shape": [42]}})
    bench.check_dataset({**state, "observation.images.base_camera": {"shape": [3, 64, 64]}})


def test_reused_fm_checkpoint_must_match_the_run(tmp_path):
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / "config.json").write_text(json.dumps({"type": "flow_matching"}))
    assert _args(tmp_path, f"--fm_checkpoint={ckpt}").fm_checkpoint == ckpt  # a folder with a config.json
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
    a = parse_cli(bench.FmVsDiffusionConfig, [f"--output_dir={tmp_path / 'o'}", "--collect_episodes=3"])
    assert (a.collect_episodes, a.dataset.root) == (3, None)
    a.dataset.root = tmp_path / "o" / "data"
    cmd = bench.collect_cmd(a)
    assert cmd[0] == sys.executable and Path(cmd[1]).is_file()
    assert "--env.privileged_state=true" in cmd and "--env.obs_mode=state" in cmd and "--n_episodes=3" in cmd
    # the flags are the collection CLI's
    from lerobot_flowmpc.datasets.cli import CollectConfig

    cfg = parse_cli(CollectConfig, cmd[2:])
    assert (cfg.n_episodes, cfg.env.obs_mode, cfg.env.privileged_state) == (3, "state", True)
    assert cfg.dataset.root == str(a.dataset.root)


def test_table_rows():
    ci = {"successes": 41, "n": 100, "ci_low": 0.3187, "ci_high": 0.5080, "rate": 0.41}
    anytime = {"successes": 47, "n": 100, "ci_low": 0.3752, "ci_high": 0.5667, "rate": 0.47}
    rows = [{"label": "FM", "n_episodes": 100, "anytime": anytime, "end": ci, "train_s": None,
             "train_cpu_s": None, "eval_s": 120.0, "eval_cpu_s": 60.0},
            {"label": "diffusion", "n_episodes": 100, "anytime": ci, "end": ci, "train_s": 900.0,
             "train_cpu_s": 600.0, "eval_s": 600.0, "eval_cpu_s": 300.0}]
    lines = bench.table(rows).splitlines()
    assert lines[0].startswith("| policy | episodes | end success [95% CI] | anytime success [95% CI] |")
    assert lines[2] == ("| FM | 100 | 41/100 [0.32, 0.51] | 47/100 [0.38, 0.57] | reused checkpoint | "
                        "2.0 min / 1.0 CPU-min |")
    assert lines[3].endswith("| 15.0 min / 10.0 CPU-min | 10.0 min / 5.0 CPU-min |")


def test_a_stage_is_run_through_the_demo_runner_timed_and_logged(tmp_path, capsys):
    log = tmp_path / "ok.log"
    wall, cpu = bench._run([sys.executable, "-c", "print('stage', 'output')"], log)
    assert log.read_text() == "stage output\n"
    assert wall > 0 and cpu >= 0
    out = capsys.readouterr().out
    assert out.startswith("$ -c print(") and "stage output" not in out  # quiet: the log keeps it
    with pytest.raises(SystemExit, match=r"stage failed \(exit 3\).*see .*bad\.log"):
        bench._run([sys.executable, "-c", "print('last', 'words'); exit(3)"], tmp_path / "bad.log")
    assert "last words" in capsys.readouterr().out  # the failing stage's tail is shown
