"""benchmarks/bench_branched_q.py end to end on the CPU sim: branched rollouts in two processes, the Q
fine-tune on their outcomes, the FM and rerank by the fine-tuned Q evaluated on the same seeds; refusals."""

import json
import shutil
from pathlib import Path

import pytest
import torch
from conftest import load_benchmark, save_flowmpc_checkpoint
from safetensors.torch import load_file, save_file

from lerobot_flowmpc.demo.pipeline import CKPT
from lerobot_flowmpc.policies.flowmpc.modeling_flowmpc import FlowMPCPolicy

bb = load_benchmark("bench_branched_q.py")
SAMPLES = load_benchmark("chunk_ranking.py").SAMPLES
K = 3


def _run_dir(fm_checkpoint, root):
    """A benchmark output folder as bench_fm_vs_flowmpc.py leaves it: summary.json, the FM, an online
    FlowMPC checkpoint (untrained world model; state obs, 8-step episodes)."""
    fm = fm_checkpoint(state_dim=42, with_camera=False)
    shutil.copytree(fm, root / "fm" / CKPT)
    save_flowmpc_checkpoint(fm_checkpoint, 42, root / "flowmpc_online" / CKPT, num_fm_samples=K)
    (root / "summary.json").write_text(json.dumps({"task": "PickCube-v1", "obs_mode": "state",
                                                   "size": {"episode_length": 8, "camera_size": 64}}))
    return root


def _plant_outcomes(run_parallel):
    """``run_parallel`` that, after the real branched rollouts, relabels each saved chunk as a success
    where its first action's first coordinate is above the point's median (an untrained FM never
    succeeds in 8 steps, and the fine-tune needs points with both outcomes)."""
    def run(jobs, workers):
        run_parallel(jobs, workers)
        for cmd, _ in jobs:
            part = next(a.split("=", 1)[1] for a in cmd if a.startswith("--output_dir="))
            samples = load_file(f"{part}/{SAMPLES}")
            first = samples["proposals"][:, :, 0, 0]  # (P, K)
            samples["end"] = first > first.median(dim=1, keepdim=True).values  # (P, K)
            save_file(samples, f"{part}/{SAMPLES}")
            table = json.loads((path := Path(part) / "chunk_ranking.json").read_text())
            for point, end in zip(table["points"], samples["end"].tolist(), strict=True):
                point["end"] = end
            path.write_text(json.dumps(table))
    return run


@pytest.mark.slow
def test_branch_finetune_and_paired_evaluation_from_a_benchmark_folder(fm_checkpoint, tmp_path, monkeypatch,
                                                                       capsys):
    run = _run_dir(fm_checkpoint, tmp_path / "run")
    out = tmp_path / "out"
    args = [f"--run_dir={run}", "--branch_points=3", "--branch_seed=7", f"--num_chunks={K}", "--jobs=2",
            "--eval_episodes=2", "--eval_seed=50", "--eval_batch=2"]
    monkeypatch.setattr(bb, "run_parallel", _plant_outcomes(bb.run_parallel))
    results = bb.main([*args, f"--output_dir={out}"])
    assert list(results) == ["FM", bb.LABEL]
    seeds = [(r["n_episodes"], [e["seed"] for e in r["episodes"]]) for r in results.values()]
    assert seeds == [(2, [50, 51])] * 2  # both policies on the same seeds
    assert (results[bb.LABEL]["overrides"], results[bb.LABEL]["path"]) == (bb.RERANK_FIRST,
                                                                           str(out / "q_on_branches"))
    parts = sorted((out / "branches").iterdir())
    assert [[(p["seed"], p["t"]) for p in json.loads((part / "chunk_ranking.json").read_text())["points"]]
            for part in parts] == [[(7, 0), (8, 0)], [(9, 0)]]  # two processes, one seed range each, t = 0
    printed = capsys.readouterr().out
    assert "Q fine-tuned (300 steps, lr 0.0003, anchor 1.0), each folder on the others" in printed
    tuned, online = (FlowMPCPolicy.from_pretrained(p) for p in (out / "q_on_branches", run / "flowmpc_online"
                                                                / CKPT))
    before, after = online.state_dict(), tuned.state_dict()
    assert {k.split(".")[1] for k in before if not torch.equal(before[k], after[k])} == {"_q"}
    md = (out / "results.md").read_text()
    assert "Env seeds 50-51" in md and bb.LABEL in md and (out / "comparison.png").is_file()
    meta = json.loads((out / "results.json").read_text())["meta"]
    assert (meta["options"]["branch_points"], meta["workers"], meta["seeds"]) == (3, 2, [50, 51])
    with pytest.raises(SystemExit, match=f"--output_dir={out} exists and is not empty"):
        bb.main([*args, f"--output_dir={out}"])


def test_refusals_before_any_work(tmp_path):
    with pytest.raises(SystemExit, match="summary.json not found"):
        bb.main([f"--run_dir={tmp_path}", f"--output_dir={tmp_path / 'o'}"])
    (tmp_path / "summary.json").write_text("{}")
    with pytest.raises(SystemExit, match="fm/checkpoints/last/pretrained_model not found"):
        bb.main([f"--run_dir={tmp_path}", f"--output_dir={tmp_path / 'o'}"])
    (tmp_path / "summary.json").write_text('{"task": "PickCube-v1"}')
    for stage in ("fm", "flowmpc_online"):
        (tmp_path / stage / "checkpoints" / "last" / "pretrained_model").mkdir(parents=True)
    with pytest.raises(SystemExit, match="summary.json does not name the task, obs_mode and sizes"):
        bb.main([f"--run_dir={tmp_path}", f"--output_dir={tmp_path / 'o'}"])
    assert not (tmp_path / "o").exists()
