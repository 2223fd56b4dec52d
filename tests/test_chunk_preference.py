"""The chunk preference fitted on branched rollouts: its deviations and scores exactly, a fit that finds a
planted preference, rank_proposals with it, and benchmarks/fit_chunk_preference.py end to end (held-out
table, the checkpoint it writes, chunk_ranking.py --rescore ranking with it)."""

import json

import pytest
import torch
from conftest import load_benchmark, save_flowmpc_checkpoint
from safetensors.torch import save_file

from lerobot_flowmpc.policies.flowmpc.chunk_preference import (
    EPS,
    chunk_deviations,
    fit_preference,
    preference_scores,
)
from lerobot_flowmpc.policies.flowmpc.modeling_flowmpc import FlowMPCPolicy
from lerobot_flowmpc.policies.flowmpc.planner import PlannerConfig
from lerobot_flowmpc.policies.flowmpc.rerank import rank_proposals

A = 4


def test_deviations_and_scores_are_the_formula_and_a_plain_loop():
    chunks = torch.tensor([[[[-0.5, 1.0]], [[0.0, 1.0]], [[0.5, 3.5]]]])  # (B=1, K=3, H=1, A=2)
    dev = chunk_deviations(chunks, 1)  # first coordinate: mean 0, std 0.5; second: clamped to 1, 1, 1 -> 0
    expected = torch.tensor([-0.5, 0.0, 0.5]) / (0.5 + EPS)
    torch.testing.assert_close(dev[0, :, 0, 0], expected, atol=1e-7, rtol=0)
    assert torch.equal(dev[..., 1], torch.zeros(1, 3, 1))  # bounded to [-1, 1] first: all equal
    g = torch.Generator().manual_seed(0)
    chunks, w = torch.randn(2, 5, 6, A, generator=g), torch.randn(3, A, generator=g)
    dev = chunk_deviations(chunks, 3)  # (B, K, 3, A)
    loop = torch.tensor([[sum(float(w[t, a] * dev[b, k, t, a]) for t in range(3) for a in range(A))
                          for k in range(5)] for b in range(2)])
    torch.testing.assert_close(preference_scores(chunks, w), loop, atol=1e-5, rtol=0)
    assert torch.equal(chunk_deviations(chunks[:, :1], 3), torch.zeros(2, 1, 3, A))  # one chunk: no deviation
    with pytest.raises(ValueError, match="the preference reads 7 actions of chunks of 6"):
        chunk_deviations(chunks, 7)
    with pytest.raises(ValueError, match="preference weights for 3-D actions, chunks of 4-D ones"):
        preference_scores(chunks, w[:, :3])


def planted(points: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Branch points whose chunks succeed where their second action's first coordinate lies above the
    others' (plus noise): chunks (P, 8, 6, A) in [-1, 1], end (P, 8)."""
    g = torch.Generator().manual_seed(seed)
    chunks = (torch.randn(points, 8, 6, A, generator=g) * 0.3).clamp(-1, 1)
    lead = chunk_deviations(chunks, 2)[:, :, 1, 0]  # (P, K)
    end = lead + 0.5 * torch.randn(points, 8, generator=g) > 0.3
    return chunks, end


def test_the_fit_finds_a_planted_preference_and_ignores_points_all_alike():
    chunks, end = planted(200, seed=0)
    w = fit_preference(chunks, end, n=3)  # (3, A)
    assert w.shape == (3, A) and w.abs().argmax() == 1 * A + 0 and w[1, 0] > 5 * w.abs().flatten()[1:4].max()
    test_chunks, test_end = planted(200, seed=1)
    top = test_end[torch.arange(200), preference_scores(test_chunks, w).argmax(1)].float().mean()
    assert top > 0.9 > test_end.float().mean() + 0.4  # on new points its best chunk nearly always succeeds
    alike = torch.cat([chunks, torch.randn(2, 8, 6, A)]), torch.cat([end, torch.ones(1, 8, dtype=torch.bool),
                                                                      torch.zeros(1, 8, dtype=torch.bool)])
    assert torch.equal(fit_preference(*alike, n=3), w)  # all-success and all-failure points carry nothing
    with pytest.raises(ValueError, match="no branch point has both a successful and a failed chunk"):
        fit_preference(chunks[:1], torch.ones(1, 8, dtype=torch.bool), n=3)
    with pytest.raises(ValueError, match="l2=0: must be > 0"):
        fit_preference(chunks, end, n=3, l2=0)


def test_rank_proposals_by_the_preference_reads_no_world_model():
    chunks, _ = planted(3, seed=2)
    w = torch.randn(2, A)
    chosen, scores = rank_proposals(None, torch.zeros(3, 5), chunks, PlannerConfig(), score="preference",
                                    preference=w)
    assert torch.equal(scores, preference_scores(chunks, w))
    assert torch.equal(chosen, chunks[torch.arange(3), scores.argmax(1)])
    with pytest.raises(ValueError, match="score='preference' needs preference= weights"):
        rank_proposals(None, torch.zeros(3, 5), chunks, PlannerConfig(), score="preference")


def _save_samples(folder, chunks, end, first_seed, x_dim):
    folder.mkdir()
    p = len(end)
    save_file({"x": torch.zeros(p, x_dim), "proposals": chunks.contiguous(), "end": end,
               "seed": torch.arange(first_seed, first_seed + p), "t": torch.zeros(p, dtype=torch.int64)},
              folder / "branch_samples.safetensors")


def test_fit_script_prints_held_out_rows_and_writes_a_checkpoint_that_ranks(fm_checkpoint, tmp_path, capsys):
    fit = load_benchmark("fit_chunk_preference.py")
    cr = load_benchmark("chunk_ranking.py")
    d_s = 7
    cfg, ckpt = save_flowmpc_checkpoint(fm_checkpoint, d_s, tmp_path / "flowmpc")
    hf = cfg.fm_config["horizon"]
    folders = []
    for i in range(3):
        chunks, end = planted(60, seed=10 + i)  # (P, K, 6, A): cut to the FM's horizon as saved
        chunks = chunks[:, :, :hf]  # (P, K, Hf, A)
        folders.append(tmp_path / f"part{i}")
        _save_samples(folders[-1], chunks, end, 1000 + 100 * i, d_s)
    out = tmp_path / "with_preference"
    args = [f"--policy_path={ckpt}", f"--samples=[{','.join(map(str, folders))}]", "--steps=2"]
    weights = fit.main([*args, f"--output_dir={out}"])
    printed = capsys.readouterr().out
    row = next(line for line in printed.splitlines() if line.startswith("| preference | all |"))
    assert row.startswith("| preference | all | 180 |")  # every folder's points, each fitted on the others
    loaded = FlowMPCPolicy.from_pretrained(out)
    assert torch.equal(loaded.preference, weights) and weights.shape == (2, A)
    assert json.loads((out / "config.json").read_text())["rerank_preference"] == weights.flatten().tolist()
    assert {p.name for p in out.iterdir()} == {fit.FIT_RECORD} | {p.name for p in ckpt.iterdir()}
    assert json.loads((out / fit.FIT_RECORD).read_text())["steps"] == 2  # how it was fitted
    # chunk_ranking.py --rescore ranks the saved chunks by it too: exactly the preference's own scores
    points = cr.rescore_points(cr.parse_cli(cr.ChunkRankingConfig, [
        f"--policy_path={out}", "--env.obs_mode=state", "--score_lengths=[1]", f"--rescore=[{folders[0]}]"]))
    from safetensors.torch import load_file

    saved = load_file(folders[0] / "branch_samples.safetensors")
    assert [p["scores"]["preference"] for p in points] == preference_scores(saved["proposals"],
                                                                           weights).tolist()
    with pytest.raises(SystemExit, match="is in both"):
        fit.main([f"--samples=[{folders[0]},{folders[0]}]"])
    with pytest.raises(SystemExit, match=rf"--steps={hf + 1} is longer than the saved chunks \({hf} actions"):
        fit.main([f"--samples=[{folders[0]}]", f"--steps={hf + 1}"])
    with pytest.raises(SystemExit, match="branch_samples.safetensors not found"):
        fit.main([f"--samples=[{tmp_path}]"])
    with pytest.raises(SystemExit, match="no local checkpoint folder"):
        fit.main([f"--policy_path={tmp_path / 'none'}", f"--samples=[{folders[0]}]", "--steps=2",
                  f"--output_dir={tmp_path / 'nothing'}"])
    with pytest.raises(SystemExit, match="is a 'flow_matching' checkpoint: pass a FlowMPC one"):
        fit.main([f"--policy_path={cfg.fm_policy_path}", f"--samples=[{folders[0]}]", "--steps=2",
                  f"--output_dir={tmp_path / 'nothing'}"])
    with pytest.raises(SystemExit, match=r"FM makes chunks of shape \(4, 4\) \(actions x action dim\), the "
                       r"branch points hold \(3, 4\)"):
        short = tmp_path / "short"
        _save_samples(short, chunks[:, :, :3], end, 5000, d_s)
        fit.main([f"--policy_path={ckpt}", f"--samples=[{short}]", "--steps=2",
                  f"--output_dir={tmp_path / 'o'}"])
    with pytest.raises(SystemExit, match=r"short holds chunks of shape \(3, 4\) .*part0 \(4, 4\) and 7"):
        fit.main([f"--samples=[{folders[0]},{short}]"])
    with pytest.raises(SystemExit, match=f"--output_dir={out} exists and is not empty"):  # before any work
        fit.main([*args, f"--output_dir={out}"])
    assert FlowMPCPolicy.from_pretrained(out).preference.equal(weights)  # what was there is kept


def test_q_fine_tuned_on_branch_points_ranks_them_and_changes_nothing_else(fm_checkpoint, tmp_path, capsys):
    """finetune_q_on_branches.py on planted points (success where a_0's first coordinate is high): the Q
    heads learn the order, nothing else in the checkpoint moves, and the written checkpoint scores alike."""
    ft = load_benchmark("finetune_q_on_branches.py")
    from lerobot_flowmpc.eval.metrics import auc

    d_s = 7
    cfg, ckpt = save_flowmpc_checkpoint(fm_checkpoint, d_s, tmp_path / "flowmpc")
    hf, folders = cfg.fm_config["horizon"], []
    g = torch.Generator().manual_seed(0)
    for i in range(2):
        chunks = torch.rand(40, 8, hf, A, generator=g) * 2 - 1  # (P, K, Hf, A)
        end = chunks[:, :, 0, 0] > 0.2 * torch.randn(40, 8, generator=g)  # (P, K): a_0's first coordinate
        folders.append(tmp_path / f"part{i}")
        _save_samples(folders[-1], chunks, end, 100 * i, d_s)
    args = [f"--policy_path={ckpt}", f"--samples=[{','.join(map(str, folders))}]", "--steps=60", "--lr=3e-3"]
    tuned = ft.main([*args, f"--output_dir={tmp_path / 'tuned'}"])
    rows = {cells[1].strip(): float(cells[-2]) for line in capsys.readouterr().out.splitlines()
            if line.startswith("| q") and (cells := line.split("|"))[2].strip() == "all"}  # score: AUC
    assert rows.keys() == {"q", "q before"} and rows["q"] > rows["q before"] + 0.1  # held out, folds apart
    points = ft.joined(ft.load_samples(folders))
    mixed = [i for i in range(80) if 0 < points["end"][i].sum() < 8]

    def pooled_auc(policy):
        s = ft.q_scores(policy, points)
        return sum(auc(s[i].double().numpy(), points["end"][i].numpy()) for i in mixed) / len(mixed)

    original = FlowMPCPolicy.from_pretrained(ckpt)
    assert pooled_auc(tuned) > max(0.8, pooled_auc(original) + 0.2)  # it learned the planted order
    before, after = original.state_dict(), tuned.state_dict()
    moved = {k for k in before if not torch.equal(before[k], after[k])}
    assert moved and all(k.startswith("world_model._q.") for k in moved)  # the Q heads only, targets kept
    written = FlowMPCPolicy.from_pretrained(tmp_path / "tuned")
    assert torch.equal(ft.q_scores(written, points), ft.q_scores(tuned, points))
    record = load_benchmark("fit_chunk_preference.py").FIT_RECORD  # how it was fitted, beside every file
    assert {p.name for p in (tmp_path / "tuned").iterdir()} == {p.name for p in ckpt.iterdir()} | {record}
    with pytest.raises(SystemExit, match="exists and is not empty"):  # before any fit; what is there is kept
        ft.main([*args, f"--output_dir={tmp_path / 'tuned'}"])
    assert torch.equal(ft.q_scores(FlowMPCPolicy.from_pretrained(tmp_path / "tuned"), points),
                       ft.q_scores(tuned, points))
    alike = tmp_path / "alike"
    _save_samples(alike, torch.zeros(3, 8, hf, A), torch.ones(3, 8, dtype=torch.bool), 900, d_s)
    with pytest.raises(SystemExit, match="no branch point has both a successful and a failed chunk"):
        ft.main([f"--policy_path={ckpt}", f"--samples=[{alike}]", "--steps=1"])
    wide = tmp_path / "wide"
    _save_samples(wide, chunks, end, 900, d_s + 1)
    with pytest.raises(SystemExit, match=f"states of width {d_s + 1}, the world model of .* takes {d_s}"):
        ft.main([f"--policy_path={ckpt}", f"--samples=[{wide}]", "--steps=1"])
