"""The main job's pipeline end to end at toy size: every stage runs for real, outputs are complete."""

import dataclasses
import json
from pathlib import Path

import draccus
import numpy as np
import pyarrow.parquet as pq
import pytest

from lerobot_flowmpc.cli_config import parse_cli
from lerobot_flowmpc.demo import BENCH, FULL, TOY, DemoConfig, run_demo
from lerobot_flowmpc.demo.config import BENCH_RGB, ToySize, rerank_row_rule
from lerobot_flowmpc.demo.pipeline import (
    CONTROL_LABEL,
    MEDOID_LABEL,
    RERANK_LABELS,
    eval_variants,
    fm_camera_args,
    fm_policy_args,
)
from lerobot_flowmpc.demo.processes import merge_parts, seed_ranges
from lerobot_flowmpc.eval.metrics import EpisodeResult, wilson_interval
from lerobot_flowmpc.eval.rollouts import Variant, load_policy_config, variant_result
from lerobot_flowmpc.policies.flow_matching.configuration_flow_matching import FlowMatchingConfig
from lerobot_flowmpc.policies.flowmpc.configuration_flowmpc import FlowMPCConfig


def test_demo_options_presets_and_one_line_errors(tmp_path, capsys):
    assert parse_cli(DemoConfig, []).size == FULL and FULL.online_steps == 1500 and BENCH.online_steps == 8000
    rgb = parse_cli(DemoConfig, ["--obs_mode=rgb", "--size.type=bench_rgb"]).size
    assert rgb == BENCH_RGB and (rgb.fm_steps, rgb.online_steps, rgb.online_eval_freq) == (8000, 8000, -1)
    cfg = parse_cli(DemoConfig, ["--size.type=toy", "--size.fm_steps=5", "--size.fm_down_dims=[8,16]",
                                 "--expert=sac", f"--expert_path={tmp_path}"])
    assert cfg.size == ToySize(fm_steps=5, fm_down_dims=(8, 16)) and cfg.size.episodes == TOY.episodes
    assert (cfg.expert, cfg.expert_path) == ("sac", tmp_path)
    assert parse_cli(DemoConfig, ["--size.episodes=7"]).size.fm_steps == FULL.fm_steps  # full is the default
    for argv, message in [
        (["--size.fm_steps=-1"], "error: FullSize: size.fm_steps=-1: sizes must be >= 0; fix "
         "--size.fm_steps"),
        (["--obs_mode=depth"], "error: DemoConfig: obs_mode='depth': choose one of ('rgb', 'state'); fix "
         "--obs_mode"),
        ([f"--expert_path={tmp_path}"], "error: DemoConfig: --expert_path is only used with --expert=sac: "
         "add --expert=sac or drop it"),
        (["--size.camera_size=48"], "error: FullSize: size.fm_crop=56 is larger than the 48-pixel frames the "
         "encoder sees; fix --size.fm_crop (0: no crop)"),
        (["--size.fm_resize=32"], "error: FullSize: size.fm_crop=56 is larger than the 32-pixel frames the "
         "encoder sees; fix --size.fm_crop (0: no crop)"),
        (["--flowmpc_mode=rerank", "--control=true"], "error: DemoConfig: --control=true is the paper's "
         "planner with trust_radius=0, but flowmpc_mode='rerank': add --flowmpc_mode=flowmpc or drop "
         "--control"),
        (["--size.fm_aux_coef=1.0"], "error: DemoConfig: size.fm_aux_coef=1.0 regresses the privileged state "
         "from the camera latent: add --obs_mode=rgb or drop --size.fm_aux_coef"),
        (["--reward_mode=dense"], "error: DemoConfig: reward_mode='dense': choose one of ('sparse', "
         "'normalized_dense'); fix --reward_mode"),
        (["--size.fm_ema_decay=1.0"], "error: FullSize: size.fm_ema_decay=1.0: must be below 1 (e.g. 0.999; "
         "0: no EMA); fix --size.fm_ema_decay"),
        (["--size.fm_pool=avg"], "error: FullSize: size.fm_pool='avg': choose one of ('spatial_softmax', "
         "'flatten'); fix --size.fm_pool"),
        (["--rerank_rule=q"], "error: DemoConfig: rerank_rule='q': choose one of ('j', 'pool_q'); fix "
         "--rerank_rule"),
        (["--rerank_rule=pool_q", "--rerank=false"], "error: DemoConfig: rerank_rule='pool_q' sets the "
         "rerank row, which runs only with --flowmpc_mode=flowmpc --rerank=true: add those or drop "
         "--rerank_rule"),
        (["--flowmpc_mode=mpc", "--rerank_rule=j"], "error: DemoConfig: flowmpc_mode='mpc': choose one of "
         "('flowmpc', 'rerank'); fix --flowmpc_mode"),
        (["--obs_mode=rgb", "--size.num_fm_samples=2"], "error: DemoConfig: size.num_fm_samples=2: the "
         "pool_q rerank row chooses among 4 FM chunks; raise --size.num_fm_samples or pass --rerank_rule=j"),
        (["--eval_seed=200"], "error: DemoConfig: eval_seed=200: the evaluation seeds 200-299 must lie in "
         "100000-299999, apart from the demonstrations' and the online phase's (10000+, 300000+); fix "
         "--eval_seed"),
        (["--eval_seed=299950"], "error: DemoConfig: eval_seed=299950: the evaluation seeds 299950-300049 "
         "must lie in 100000-299999, apart from the demonstrations' and the online phase's (10000+, "
         "300000+); fix --eval_seed"),
    ]:
        with pytest.raises(SystemExit) as err:
            parse_cli(DemoConfig, argv)
        assert err.value.code == 1 and capsys.readouterr().err.splitlines() == [message]
    (tmp_path / "used").mkdir()
    (tmp_path / "used" / "results.md").write_text("kept")
    with pytest.raises(SystemExit, match="exists and is not empty: pass a new --output_dir"):
        run_demo(tmp_path / "used", TOY, quiet=True)
    assert [f.name for f in (tmp_path / "used").iterdir()] == ["results.md"]  # nothing written, nothing lost


def test_evaluation_rows_per_rerank_rule_and_their_policy_configs(tmp_path):
    """The rerank row per rule, the medoid beside pool_q, and the overrides loaded onto a stored config."""
    assert parse_cli(DemoConfig, []).rerank_rule is None  # resolved by obs_mode in run_demo
    assert [rerank_row_rule(None, obs, "flowmpc", True) for obs in ("rgb", "state")] == ["pool_q", "j"]
    assert rerank_row_rule("j", "rgb", "flowmpc", True) == "j"  # given, it is kept
    assert rerank_row_rule("pool_q", "rgb", "rerank", True) is None  # FlowMPC itself reranks: no row
    assert rerank_row_rule(None, "rgb", "flowmpc", False) is None  # --rerank=false
    ckpt = tmp_path / "online"
    FlowMPCConfig(device="cpu").save_pretrained(ckpt)  # mode=flowmpc, rerank_score=j as trained

    def rows(**kw):
        variants, ablations = eval_variants(tmp_path / "fm", ckpt, tmp_path / "offline", **kw)
        return [(v.label, v.overrides) for v in variants], [v.label for v in ablations]

    fm_flowmpc = [("FM", []), ("FlowMPC", [])]
    assert rows(rerank_row=None) == (fm_flowmpc, [])
    assert rows(rerank_row="j") == (fm_flowmpc + [("FlowMPC rerank", ["--mode=rerank"])], [])
    pool_q, abl = rows(rerank_row="pool_q", control=True, ablations=True)
    assert [label for label, _ in pool_q] == ["FM", "FlowMPC", RERANK_LABELS["pool_q"], MEDOID_LABEL,
                                              CONTROL_LABEL]
    assert abl == ["mppi (no FM proposals)", "no online data", "no constraint"]
    assert rows(flowmpc_mode="rerank", rerank_row=None, control=True) == (fm_flowmpc, [])  # FlowMPC reranks
    loaded = {label: load_policy_config(Variant(label, str(ckpt), overrides)) for label, overrides in pool_q}
    fields = ("mode", "rerank_score", "rerank_pool", "rerank_horizon")
    got = {label: tuple(getattr(cfg, f) for f in fields) for label, cfg in loaded.items()}
    assert got[RERANK_LABELS["pool_q"]] == ("rerank", "q", 4, 0)  # the 25th-28th runs' pool-Q checkpoint
    assert got[MEDOID_LABEL] == ("rerank", "consensus", 0, 0)  # their medoid-alone checkpoint
    assert got["FlowMPC"] == ("flowmpc", "j", 0, 1)  # the stored planner, untouched


def test_fm_camera_flags_parse_to_the_preset_encoder():
    """The flags the pipeline gives lerobot-train build the camera encoder each preset names."""
    aux = dataclasses.replace(BENCH_RGB, fm_aux_coef=0.5)
    for size, crop in ((FULL, (56, 56)), (BENCH_RGB, None), (aux, None)):  # bench_rgb: no crop ("null")
        args = [a.replace("--policy.", "--") for a in fm_camera_args(size)]
        cfg = draccus.parse(FlowMatchingConfig, args=args)
        resize = (size.fm_resize, size.fm_resize) if size.fm_resize else None
        assert (cfg.vision_backbone, cfg.crop_shape, cfg.resize_shape, cfg.small_conv_channels,
                cfg.small_conv_pool, cfg.small_conv_out_relu, cfg.aux_env_state_coef) == (
            "small_conv", crop, resize, size.fm_conv_channels, size.fm_pool, size.fm_out_relu,
            size.fm_aux_coef)
    assert FULL.fm_out_relu and not BENCH_RGB.fm_out_relu  # both values reach the encoder


def test_fm_policy_flags_parse_to_the_preset_fm():
    """Every FM flag the pipeline gives lerobot-train reaches the FM's config, the EMA decay included."""
    ema = dataclasses.replace(FULL, fm_ema_decay=0.999)
    for size, obs_mode in ((FULL, "state"), (ema, "state"), (ema, "rgb")):
        args = [a.replace("--policy.", "--") for a in fm_policy_args(size, obs_mode) if "type=" not in a]
        cfg = draccus.parse(FlowMatchingConfig, args=args)
        assert (cfg.horizon, cfg.n_action_steps, cfg.down_dims, cfg.num_inference_steps, cfg.optimizer_lr,
                cfg.ema_decay) == (size.fm_horizon, size.fm_n_action_steps, size.fm_down_dims,
                                   size.fm_inference_steps, size.fm_lr, size.fm_ema_decay)
        assert (cfg.vision_backbone == "small_conv") == (obs_mode == "rgb")


@pytest.mark.slow
def test_demo_toy_pipeline(tmp_path, capsys):
    out = tmp_path / "demo"
    result = run_demo(out, TOY, quiet=True, ablations=True, control=True, eval_jobs=1)  # in-process eval
    printed = capsys.readouterr().out
    for stage in range(1, 6):
        assert f"=== [{stage}/5]" in printed  # progress through every stage
    for name in ("results.md", "results.json", "comparison.png", "summary.json", "curve.png"):
        assert (out / name).is_file()
    for ckpt in ("fm", "flowmpc_offline", "flowmpc_online"):
        assert (out / ckpt / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()
    res = json.loads((out / "results.json").read_text())["results"]
    assert list(res) == ["FM", "FlowMPC", "FlowMPC rerank", CONTROL_LABEL, "mppi (no FM proposals)",
                         "no online data", "no constraint"]
    assert res[CONTROL_LABEL]["overrides"] == ["--trust_radius=0.0"]  # the FM's chunks through the planner
    assert res["no constraint"]["overrides"] == ["--trust_radius=null", "--trust_scale=null",
                                                 "--anchor_margin=null"]
    assert not list((out / "logs").glob("eval_*.log"))  # evaluated in this process
    online_cfg = json.loads((out / "flowmpc_online" / "checkpoints" / "last" / "pretrained_model" /
                             "config.json").read_text())
    assert ((online_cfg["mode"], online_cfg["trust_scale"], online_cfg["anchor_margin"])
            == ("flowmpc", 1.0, 0.5))
    curve = json.loads((out / "flowmpc_online" / "curve.json").read_text())
    one_round = TOY.online_envs * TOY.episode_length  # the first collection round passes online_steps
    assert [p["env_steps"] for p in curve["points"]] == [0, one_round] and curve["fm"] is not None
    fm_seeds = [e["seed"] for e in res["FM"]["episodes"]]
    assert fm_seeds == [e["seed"] for e in res["FlowMPC"]["episodes"]]  # same seeds for both
    assert len(fm_seeds) == TOY.eval_episodes
    for agg in res.values():
        k = agg["end"]["successes"]
        assert (agg["end"]["ci_low"], agg["end"]["ci_high"]) == wilson_interval(k, TOY.eval_episodes)
    table = (out / "results.md").read_text()
    assert "| FM | 2 |" in table and "| FlowMPC | 2 |" in table and table in printed
    assert table.startswith("Env seeds 100000-100001") and "| vs FM | paired episodes | metric |" in table
    assert f"| vs {CONTROL_LABEL} | paired episodes |" in table  # the planner against its control too
    summary = json.loads((out / "summary.json").read_text())
    stages = {"collect", "fm_train", "flowmpc_offline_train", "flowmpc_online", "eval"}
    assert set(summary["stage_seconds"]) == stages == set(summary["stage_cpu_seconds"])
    assert summary["rerank_rule"] == "j"  # the default with the flat state
    assert result["results"]["FM"]["n_episodes"] == TOY.eval_episodes


@pytest.mark.slow
def test_demo_toy_pipeline_with_a_sac_expert_and_the_latent_world_model(tmp_path, capsys):
    out = tmp_path / "demo"
    size = dataclasses.replace(TOY, eval_batch=1)  # two seed ranges of one episode per policy
    # eval_jobs=2: flowmpc-eval processes (the toy pipeline above evaluates in-process)
    result = run_demo(out, size, quiet=True, expert="sac", world_model="latent", horizon=2, eval_jobs=2,
                      reward_mode="normalized_dense", eval_seed=150_000,  # ManiSkill's shaped reward
                      rerank_rule="pool_q")  # the camera benchmark's rerank rows on the state toy
    printed = capsys.readouterr().out
    for stage in range(1, 7):
        assert f"=== [{stage}/6]" in printed  # the SAC expert is trained first
    assert "$ -m lerobot_flowmpc.experts.sac.cli --env.task=PickCube-v1" in printed
    sac_metrics = [json.loads(line) for line in (out / "sac" / "metrics.jsonl").read_text().splitlines()]
    assert max(m["env_steps"] for m in sac_metrics if "env_steps" in m) == TOY.sac_steps
    info = json.loads((out / "data" / "meta" / "info.json").read_text())
    assert info["total_episodes"] == TOY.episodes
    env_meta = json.loads((out / "data" / "meta" / "maniskill_env.json").read_text())
    assert env_meta["reward_mode"] == "normalized_dense"  # the online phase checked its env against it
    rewards = np.concatenate([pq.read_table(f, columns=["next.reward"]).column(0).to_numpy()
                              for f in sorted((out / "data" / "data").rglob("*.parquet"))])
    assert len(rewards) == TOY.episodes * TOY.episode_length and 0.0 <= rewards.min() <= rewards.max() <= 1.0
    assert ((rewards > 0) & (rewards < 1)).any()  # shaped, not binary
    summary = json.loads((out / "summary.json").read_text())
    assert (summary["expert"], summary["expert_path"]) == ("sac", str(out / "sac"))
    assert (summary["reward_mode"], summary["eval_seed"]) == ("normalized_dense", 150_000)
    assert summary["rerank_rule"] == "pool_q"
    online_cfg = json.loads((out / "flowmpc_online" / "checkpoints" / "last" / "pretrained_model" /
                             "config.json").read_text())
    assert (online_cfg["world_model"], online_cfg["horizon"]) == ("latent", 2)  # the paper's YCB variant
    assert set(summary["stage_seconds"]) == {"sac_train", "collect", "fm_train", "flowmpc_offline_train",
                                             "flowmpc_online", "eval"}
    pool_q = RERANK_LABELS["pool_q"]
    assert list(result["results"]) == ["FM", "FlowMPC", pool_q, MEDOID_LABEL]
    assert result["results"][MEDOID_LABEL]["overrides"] == ["--mode=rerank", "--rerank_score=consensus",
                                                            "--rerank_horizon=0"]
    # one flowmpc-eval per seed range and set of overrides: FM and FlowMPC share theirs, the others their own
    eval_logs = sorted(p.name for p in (out / "logs").glob("eval_*.log"))
    assert eval_logs == [f"eval_{k:02d}.log" for k in range(6)]
    parts = [json.loads((out / "eval_parts" / f"{k:02d}" / "results.json").read_text())["results"]
             for k in range(6)]
    assert [sorted(part) for part in parts] == [["FM", "FlowMPC"]] * 2 + [[pool_q]] * 2 + [[MEDOID_LABEL]] * 2
    assert f"| vs {MEDOID_LABEL} | paired episodes |" in (out / "results.md").read_text()  # pool_q's pairs
    for label, res in result["results"].items():  # the two ranges merged back in seed order
        assert [e["seed"] for e in res["episodes"]] == [150_000, 150_001] and res["n_episodes"] == 2, label
        part_s = [part[label]["eval_s"] for part in parts if label in part]
        assert len(part_s) == 2 and res["eval_s"] == sum(part_s)


def test_seed_ranges_split_whole_batches():
    assert seed_ranges(200, 2, 10, 100_000) == [(100_000, 100), (100_100, 100)]
    assert seed_ranges(25, 2, 10, 0) == [(0, 20), (20, 5)]  # 12.5 rounded up to two batches of 10
    assert seed_ranges(2, 2, 10, 0) == [(0, 2)]  # fewer episodes than one batch: one range
    assert seed_ranges(7, 3, 1, 5) == [(5, 3), (8, 3), (11, 1)]
    assert seed_ranges(4, 1, 3, 0) == [(0, 4)]
    for n, parts, batch in ((200, 2, 10), (101, 4, 10), (7, 3, 2), (1, 5, 1)):
        ranges = seed_ranges(n, parts, batch, 0)
        assert len(ranges) <= parts and sum(k for _, k in ranges) == n  # every seed once, in order
        assert [first for first, _ in ranges] == [sum(k for _, k in ranges[:i]) for i in range(len(ranges))]


def test_merged_seed_ranges_equal_one_evaluation_of_all_seeds():
    episodes = [EpisodeResult(seed=100 + i, anytime=i % 2 == 0, end=i % 3 == 0, sum_reward=float(i),
                              length=50) for i in range(5)]
    variant = Variant("FlowMPC", "ckpt", ["--mode=rerank"])
    parts = [variant_result(variant, episodes[:3], 2.0), variant_result(variant, episodes[3:], 1.5)]
    assert merge_parts(variant, parts) == variant_result(variant, episodes, 3.5)


def test_variants_with_the_same_overrides_share_a_process_per_seed_range(tmp_path, monkeypatch):
    """evaluate_in_processes: one flowmpc-eval per seed range and set of overrides, each result merged back
    from its own ranges in seed order, in the variants' order."""
    from lerobot_flowmpc.demo import processes

    def fake_run(jobs, workers):  # each job writes what flowmpc-eval would: one result per --label
        assert workers == 2
        for cmd, _ in jobs:
            flag = {a.partition("=")[0]: a.partition("=")[2] for a in cmd if "=" in a}
            seed, n = int(flag["--seed"]), int(flag["--n_episodes"])
            episodes = [EpisodeResult(seed=s, anytime=True, end=s % 2 == 0, sum_reward=0.0, length=5)
                        for s in range(seed, seed + n)]
            labels = [a.removeprefix("--label=") for a in cmd if a.startswith("--label=")]
            out = Path(flag["--output_dir"])
            out.mkdir(parents=True)
            (out / "results.json").write_text(json.dumps({"results": {
                label: variant_result(Variant(label, "p"), episodes, 1.0) for label in labels}}))
            jobs_seen.append(cmd[3:])

    jobs_seen: list[list[str]] = []
    monkeypatch.setattr(processes, "run_parallel", fake_run)
    fm, planner = Variant("FM", "fm"), Variant("FlowMPC", "wm")
    rerank, abl = Variant("rerank", "wm", ["--mode=rerank"]), Variant("offline", "off")
    results = processes.evaluate_in_processes([([fm, planner, rerank], 20), ([abl], 10)], ["--env.task=T"], 5,
                                              100, tmp_path, tmp_path, workers=2)
    assert [job[:4] for job in jobs_seen] == [
        ["--env.task=T", "--policy.path=fm", "--policy.path=wm", "--label=FM"]] * 2 + [
        ["--env.task=T", "--policy.path=wm", "--label=rerank", "--policy.mode=rerank"]] * 2 + [
        ["--env.task=T", "--policy.path=off", "--label=offline", "--n_episodes=5"]] * 2
    seeds = [next(a for a in job if a.startswith("--seed=")) for job in jobs_seen]
    assert seeds == ["--seed=100", "--seed=110"] * 2 + ["--seed=100", "--seed=105"]  # 10 ablation episodes
    assert list(results) == ["FM", "FlowMPC", "rerank", "offline"]
    for label, n in (("FM", 20), ("FlowMPC", 20), ("rerank", 20), ("offline", 10)):
        assert [e["seed"] for e in results[label]["episodes"]] == list(range(100, 100 + n))
        assert results[label]["eval_s"] == 2.0 and results[label]["end"]["successes"] == n // 2
    with pytest.raises(ValueError, match=r"variant labels must be unique, got \['FM', 'FM'\]"):
        processes.evaluate_in_processes([([fm], 4), ([Variant("FM", "other")], 4)], [], 2, 0, tmp_path,
                                        tmp_path, 2)  # refused before any process starts
