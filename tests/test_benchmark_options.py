"""The options of the scripts in benchmarks/ (draccus configs read with `parse_cli`): a short command line
parses into the config, a bad value is refused with one line on stderr and exit status 1, by `parse_cli` and
by the script's `main` before it runs anything. Nothing is benchmarked here."""

from pathlib import Path

import pytest
from conftest import BENCHMARKS, load_benchmark

from lerobot_flowmpc.cli_config import parse_cli

# (script, config class, argv, expected field values, [(bad argv, its one stderr line)])
CASES = [
    ("bench_convert.py", "ConvertBenchConfig",
     ["--n_episodes=[20,100,300]", "--recorded=20", "--converters=[ours h264,ours av1]"],
     {"n_episodes": [20, 100, 300], "recorded": 20, "converters": ["ours h264", "ours av1"], "repeats": 2,
      "steps": 50, "camera": 128, "output_dir": "outputs/bench_convert", "before": None, "record_to": None},
     [(["--repeats=0"], "error: ConvertBenchConfig: repeats=0: must be >= 1; fix --repeats"),
      (["--converters=[ours h265]"], "error: ConvertBenchConfig: converters=['ours h265']: unknown "
       "['ours h265'], pick from ['maniskill', 'ours av1', 'ours h264', 'ours image']; fix --converters"),
      (["--converters=[before]"], "error: ConvertBenchConfig: converters=['before']: unknown ['before'], "
       "pick from ['maniskill', 'ours av1', 'ours h264', 'ours image']; fix --converters"),
      (["--n_episodes=[0]"], "error: ConvertBenchConfig: recorded=0 (the largest of n_episodes=[0]): must "
       "be >= 1; fix --recorded or --n_episodes"),
      (["--recorded=-1"], "error: ConvertBenchConfig: recorded=-1: must be >= 1; fix --recorded or "
       "--n_episodes")]),
    ("bench_flow_matching.py", "FlowMatchingBenchConfig",
     ["--down_dims=[256,512,1024]", "--vision_backbone=resnet18", "--device=cuda"],
     {"down_dims": [256, 512, 1024], "vision_backbone": "resnet18", "device": "cuda", "torch_threads": 1,
      "fm_steps": 10, "num_samples": 24, "ddpm_iters": 2},
     [(["--down_dims=[]"], "error: FlowMatchingBenchConfig: down_dims=[]: name at least one U-Net width; "
       "fix --down_dims")]),
    ("bench_latent_cache.py", "LatentCacheBenchConfig", ["--updates=5", "--vision_backbone=resnet18"],
     {"updates": 5, "vision_backbone": "resnet18", "n_episodes": 6, "episode_length": 50, "batch_size": 64,
      "warmup": 3, "num_workers": 0, "world_model": "latent", "horizon": 3, "device": "cpu"},
     [(["--updates=x"], "error: `updates`: Couldn't parse 'x' into an int (invalid literal for int() with "
       "base 10: 'x')")]),
    ("bench_planner.py", "PlannerBenchConfig",
     ["--preset=cpu", "--batches=[1,8]", "--horizons=[3]", "--state_dim=42",
      "--output_json=rows.json"],
     {"preset": "cpu", "batches": [1, 8], "horizons": [3], "state_dim": 42, "image_size": 64, "reps": 5,
      "torch_threads": 0, "output_json": Path("rows.json")},
     [(["--preset=gpu"], "error: PlannerBenchConfig: preset='gpu': choose one of ('paper', 'cpu'); fix "
       "--preset"),
      (["--state-dim=42"], "error: unrecognized arguments: --state-dim=42")]),
    ("bench_sac_expert.py", "SACExpertBenchConfig",
     ["--checkpoint=outputs/sac_pickcube", "--n_episodes=5", "--curve=true"],
     {"checkpoint": "outputs/sac_pickcube", "n_episodes": 5, "curve": True, "seed": 0, "n_envs": 1,
      "sim_backend": "cpu"},
     [(["--checkpoint=x", "--n_episodes=0"], "error: SACExpertBenchConfig: n_episodes=0: must be >= 1; fix "
       "--n_episodes"),
      (["--checkpoint=x", "--sim_backend=tpu"], "error: SACExpertBenchConfig: sim_backend='tpu': choose one "
       "of ('cpu', 'gpu'); fix --sim_backend"),
      (["--n_episodes=5"], "error: SACExpertBenchConfig: no checkpoint: pass --checkpoint=<run or checkpoint "
       "folder>")]),
    ("bench_scripted_expert.py", "ScriptedExpertBenchConfig",
     ["--control_mode=[pd_ee_delta_pos]", "--n_envs=2", "--seed=7"],
     {"control_mode": ["pd_ee_delta_pos"], "n_envs": 2, "seed": 7, "task": "PickCube-v1",
      "n_episodes": 100},
     [(["--control_mode=[]"], "error: ScriptedExpertBenchConfig: control_mode=[]: name at least one control "
       "mode; fix --control_mode"),
      (["--n-envs=2"], "error: unrecognized arguments: --n-envs=2")]),
    ("bench_train_throughput.py", "ThroughputConfig",
     ["--output_dir=out", "--num_workers=[0,2]", "--policies=[flow_matching]", "--steps=60"],
     {"output_dir": Path("out"), "num_workers": [0, 2], "policies": ["flow_matching"], "steps": 60,
      "warmup": 20, "obs_modes": ["state", "rgb"], "batch_size": 32},
     [(["--output_dir=o", "--policies=[act]"], "error: ThroughputConfig: policies=['act']: choose from "
       "('flow_matching', 'diffusion'); fix --policies"),
      (["--output_dir=o", "--steps=25"], "error: ThroughputConfig: warmup=20: must leave at least one log "
       "interval of the 25 steps; fix --warmup or --steps"),
      (["--steps=60"], "error: ThroughputConfig: no output folder: pass --output_dir=<new folder>")]),
    ("camera_fm_probe.py", "ProbeConfig", ["--policy_path=fm", "--datasets=[a,b]"],
     {"policy_path": "fm", "datasets": ["a", "b"], "n_windows": 256, "seed": 0},
     [(["--datasets=[a]"], "error: ProbeConfig: pass --policy_path=<FM checkpoint> and "
       "--datasets='[<root>, ...]'"),
      (["--policy_path=fm", "--datasets=[a]", "--n_windows=1"], "error: ProbeConfig: n_windows=1: needs >= 2 "
       "windows; fix --n_windows")]),
    ("chunk_ranking.py", "ChunkRankingConfig", ["--policy_path=p", "--branch_steps=[0,4]", "--num_chunks=8"],
     {"policy_path": "p", "branch_steps": [0, 4], "num_chunks": 8, "seed": 200_000, "n_seeds": 20,
      "score_lengths": [1, 4]},
     [(["--num_chunks=8"], "error: ChunkRankingConfig: pass --policy_path=<FlowMPC checkpoint> (or "
       "--parts=[<earlier outputs>])"),
      (["--policy_path=p", "--num_chunks=1"], "error: ChunkRankingConfig: n_seeds=20, num_chunks=1: need "
       "n_seeds >= 1 and num_chunks >= 2; fix --n_seeds / --num_chunks"),
      (["--policy_path=p", "--rescore=[a]", "--output_dir=o"], "error: ChunkRankingConfig: --rescore prints "
       "the table of the saved chunks and writes nothing: drop --parts / --output_dir")]),
    ("fit_chunk_preference.py", "FitPreferenceConfig", ["--samples=[a,b]", "--steps=4"],
     {"samples": [Path("a"), Path("b")], "steps": 4, "l2": 1e-3, "output_dir": None, "policy_path": ""},
     [(["--steps=4"], "error: FitPreferenceConfig: pass --samples=[<chunk_ranking.py output folders>]"),
      (["--samples=[a]", "--steps=0"], "error: FitPreferenceConfig: steps=0, l2=0.001: need steps >= 1 and "
       "l2 > 0; fix --steps / --l2")]),
    ("finetune_q_on_branches.py", "FinetuneQConfig", ["--policy_path=p", "--samples=[a]", "--steps=5"],
     {"samples": [Path("a")], "steps": 5, "lr": 3e-4, "anchor": 1.0, "output_dir": None},
     [(["--policy_path=p"], "error: FinetuneQConfig: pass --samples=[<chunk_ranking.py output folders>]"),
      (["--policy_path=p", "--samples=[a]", "--lr=0"], "error: FinetuneQConfig: steps=300, lr=0.0, "
       "anchor=1.0: need steps >= 1, lr > 0 and anchor >= 0; fix --steps / --lr / --anchor")]),
    ("bench_branched_q.py", "BranchedQConfig", ["--run_dir=r", "--output_dir=o", "--branch_points=10"],
     {"run_dir": Path("r"), "output_dir": Path("o"), "branch_points": 10, "branch_seed": 201_000,
      "num_chunks": 16, "eval_episodes": 200, "eval_seed": 100_000, "jobs": 0},
     [(["--output_dir=o"], "error: BranchedQConfig: pass --run_dir=<bench_fm_vs_flowmpc.py output folder> "
       "and a new --output_dir"),
      (["--run_dir=r", "--output_dir=o", "--branch_seed=100150"], "error: BranchedQConfig: branch seeds "
       "100150-100519 overlap the evaluation seeds 100000-100199: the fine-tune would train on the seeds it "
       "is judged on; move --branch_seed"),
      (["--run_dir=r", "--output_dir=o", "--num_chunks=1"], "error: BranchedQConfig: branch_points=370, "
       "num_chunks=1, eval_episodes=200, eval_batch=10: need num_chunks >= 2 and the others >= 1; fix "
       "--branch_points / --num_chunks / --eval_episodes / --eval_batch"),
      (["--run_dir=r", "--output_dir=o", "--jobs=-1"], "error: BranchedQConfig: jobs=-1: must be >= 0 (0: "
       "one per core); fix --jobs")]),
    ("paired_runs.py", "PairedRunsConfig", ["--runs=[a,b]", "--label=[x,y]", "--baseline=x/FM"],
     {"runs": [Path("a"), Path("b")], "label": ["x", "y"], "baseline": "x/FM"},
     [(["--runs=[a,b]", "--label=[x]"], "error: PairedRunsConfig: got 2 --runs and 1 --label: give one name "
       "per run")]),
]


def _exit_line(call, argv, capsys) -> str:
    """The one line `call(argv)` ends the program with (exit status 1), read from stderr or the exit."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as err:
        call(argv)
    printed = capsys.readouterr().err.splitlines()
    if err.value.code == 1:  # the config's __post_init__ printed it
        assert len(printed) == 1
        return printed[0]
    assert printed == []  # a value that could not be decoded: the message is the exit's
    return err.value.code


@pytest.mark.parametrize("script, config, argv, expected, refused", CASES, ids=[c[0] for c in CASES])
def test_benchmark_options(script, config, argv, expected, refused, capsys):
    module = load_benchmark(script)
    config_class = getattr(module, config)
    assert not hasattr(module, "argparse")
    cfg = parse_cli(config_class, argv)
    assert {name: getattr(cfg, name) for name in expected} == expected
    for bad, message in refused:
        assert _exit_line(lambda a: parse_cli(config_class, a), bad, capsys) == message
        assert _exit_line(module.main, bad, capsys) == message  # main refuses it before running anything


def test_every_benchmark_reads_its_options_with_parse_cli():
    """No script in benchmarks/ still imports argparse."""
    imports = {p.name: [line for line in p.read_text().splitlines() if line.startswith(("import ", "from "))]
               for p in sorted(BENCHMARKS.glob("*.py"))}
    assert [name for name, lines in imports.items() if any("argparse" in line for line in lines)] == []


def test_throughput_reads_lerobots_own_step_timings_after_the_warmup():
    module = load_benchmark("bench_train_throughput.py")
    log = "\n".join(f"INFO ... step:{s} smpl:{s * 32} ep:1 epch:0.1 loss:0.5 grdn:1.0 lr:1e-3 updt_s:{u} "
                    f"data_s:{d} smp/s:100" for s, u, d in [(10, 0.9, 0.9), (20, 0.1, 0.05), (30, 0.3, 0.15)])
    assert module.timings(log, warmup=10) == (0.2, pytest.approx(0.1))  # steps 20 and 30 only
    assert module.timings(log.replace("step:30 ", "step:1K "), warmup=10) == (0.1, 0.05)  # K-suffixed skipped
    with pytest.raises(SystemExit, match="no timing line after the warm-up"):
        module.timings(log, warmup=30)


def _write_results(folder: Path, ends_by_label: dict[str, list[bool]], first_seed: int = 100) -> None:
    """A results.json in new ``folder``: per policy label, episodes of seeds first_seed.. with those ends."""
    import json

    from lerobot_flowmpc.eval.metrics import EpisodeResult, aggregate, episodes_to_json

    folder.mkdir()
    results = {}
    for label, ends in ends_by_label.items():
        episodes = [EpisodeResult(seed=seed, anytime=e, end=e, sum_reward=float(seed), length=50)
                    for seed, e in enumerate(ends, start=first_seed)]
        results[label] = {**aggregate(episodes), "episodes": episodes_to_json(episodes)}
    (folder / "results.json").write_text(json.dumps({"results": results}))


def test_paired_runs_pairs_policies_of_two_runs_on_their_common_seeds(tmp_path, capsys):
    module = load_benchmark("paired_runs.py")

    def run(name, ends_by_label):
        _write_results(tmp_path / name, ends_by_label)

    run("a", {"FM": [True, False, False, True]})
    run("b", {"FlowMPC": [True, True, True]})  # seeds 100-102: the common ones
    text = module.main([f"--runs=[{tmp_path / 'a'},{tmp_path / 'b'}]", "--label=[s,l]", "--baseline=s/FM"])
    assert "| l/FlowMPC | 3 | end | 1 | 3 | 0 | 2 | 0.5 |" in text
    with pytest.raises(SystemExit, match="is none of"):
        module.main([f"--runs=[{tmp_path / 'a'}]", "--label=[s]", "--baseline=s/ACT"])

    # Two trainings of the same policies, pooled: the pairs of each run, one sign test over all of them.
    run("seed1", {"FM": [True, False, False, True, False], "FlowMPC": [True, True, False, True, True]})
    run("seed2", {"FM": [False, False, True, True], "FlowMPC": [True, True, True, False]})  # 2 won, 1 lost
    runs = f"--runs=[{tmp_path / 'seed1'},{tmp_path / 'seed2'}]"
    text = module.main([runs, "--label=[one,two]", "--baseline=FM", "--pooled=true"])
    # 9 pairs; FM 2 + 2 = 4, FlowMPC 4 + 3 = 7; only FM 0 + 1, only FlowMPC 2 + 2; p = 2 * (1 + 5) / 2**5
    assert "| FlowMPC | 2 | 9 | end | 4 | 7 | 1 | 4 | 0.375 |" in text
    with pytest.raises(SystemExit, match=r"run 'one' has no policy 'ACT' \(it has \['FM', 'FlowMPC'\]\)"):
        module.main([runs, "--label=[one,two]", "--baseline=ACT", "--pooled=true"])


def test_paired_runs_joins_runs_of_one_label_as_the_whole_evaluation(tmp_path):
    """An evaluation split over two seed ranges, passed as two runs with one label, gives the tables of the
    whole evaluation; two parts with a seed in common are refused."""
    module = load_benchmark("paired_runs.py")
    fm, mpc = [True, False, False, True, True, False], [True, True, False, True, False, True]
    _write_results(tmp_path / "whole", {"FM": fm, "FlowMPC": mpc})
    _write_results(tmp_path / "fm_a", {"FM": fm[:4]})
    _write_results(tmp_path / "fm_b", {"FM": fm[4:]}, first_seed=104)
    _write_results(tmp_path / "mpc_a", {"FlowMPC": mpc[:3]})
    _write_results(tmp_path / "mpc_b", {"FlowMPC": mpc[3:]}, first_seed=103)
    whole = module.main([f"--runs=[{tmp_path / 'whole'}]", "--label=[r]", "--baseline=r/FM"])
    parts = ",".join(str(tmp_path / p) for p in ("fm_a", "mpc_a", "fm_b", "mpc_b"))
    joined = module.main([f"--runs=[{parts}]", "--label=[r,r,r,r]", "--baseline=r/FM"])
    assert joined == whole
    assert "| r/FlowMPC | 6 | end | 3 | 4 | 1 | 2 | 1 |" in joined
    with pytest.raises(SystemExit, match=r"r/FM: seed 104 is in both .*fm_b and .*whole; give runs of other"):
        module.main([f"--runs=[{tmp_path / 'fm_b'},{tmp_path / 'whole'}]", "--label=[r,r]"])
