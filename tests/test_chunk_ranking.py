"""benchmarks/chunk_ranking.py: the branching policy's actions and scores, the summary's exact numbers and
joining parts."""

import json

import numpy as np
import pytest
import torch
from conftest import load_benchmark, save_flowmpc_checkpoint
from safetensors.torch import load_file

from lerobot.utils.constants import OBS_STATE

from lerobot_flowmpc.cli_config import parse_cli
from lerobot_flowmpc.policies.flowmpc.configuration_flowmpc import FlowMPCConfig
from lerobot_flowmpc.policies.flowmpc.modeling_flowmpc import FlowMPCPolicy

cr = load_benchmark("chunk_ranking.py")

D_S, K = 7, 3


POINTS = [
    # mixed: 2 successes x 1 failure; J orders one pair right, one wrong; top chunk (0.9) succeeds
    {"seed": 5, "t": 0, "spread": 0.0, "end": [True, False, True], "scores": {"1": [0.1, 0.5, 0.9]}},
    # mixed: 1 x 2 pairs, both right; top chunk succeeds
    {"seed": 6, "t": 0, "spread": 0.0, "end": [False, True, False], "scores": {"1": [0.0, 2.0, 1.0]}},
    # all alike: no pairs, top chunk succeeds (a NaN score is never the top)
    {"seed": 5, "t": 4, "spread": 0.0, "end": [True, True, True], "scores": {"1": [0.0, float("nan"), 1.0]}},
]


def test_summary_counts_mixed_points_pools_pairs_and_takes_the_top_chunk():
    rows = {r["t"]: r for r in cr.summarize(POINTS)}
    # t = 0: both top-J chunks succeed, against FM means 2/3 and 1/3
    assert {k: rows[0][k] for k in ("score", "points", "mixed", "any", "top", "auc")} == {
        "score": "1", "points": 2, "mixed": 2, "any": 1.0, "top": 1.0, "auc": 3 / 4}
    assert rows[0]["fm"] == pytest.approx(0.5, abs=1e-12)
    assert rows[0]["gain"] == pytest.approx(0.5, abs=1e-12)  # (1 - 2/3 + 1 - 1/3) / 2
    assert rows[0]["gain_ci"] == pytest.approx(1.96 * np.std([1 / 3, 2 / 3], ddof=1) / np.sqrt(2), abs=1e-12)
    assert rows[4]["mixed"] == 0 and np.isnan(rows[4]["auc"]) and rows[4]["top"] == 1.0
    assert np.isnan(rows[4]["gain_ci"])  # one point: no interval
    assert rows["all"]["points"] == 3 and rows["all"]["auc"] == 3 / 4


def test_summary_orders_the_scores_and_keeps_those_every_point_has():
    point = {"seed": 1, "t": 0, "spread": 0.0, "end": [True, False]}
    points = [{**point, "scores": {k: [1.0, 0.0] for k in ("q", "16", "4", "1")}},
              {**point, "seed": 2, "scores": {k: [0.0, 1.0] for k in ("4", "1", "16")}}]  # older part: no q
    rows = cr.summarize(points)
    assert [(r["score"], r["t"]) for r in rows] == [(s, t) for s in ("1", "4", "16") for t in (0, "all")]
    assert [r["auc"] for r in rows] == [0.5] * 6 and [r["top"] for r in rows] == [0.5] * 6


def test_parts_are_joined_and_a_branch_point_in_two_parts_refused(tmp_path, capsys):
    for name, points in (("a", POINTS[:2]), ("b", POINTS[2:]), ("c", POINTS[:1])):
        (tmp_path / name).mkdir()
        (tmp_path / name / "chunk_ranking.json").write_text(json.dumps({"points": points}))
    rows = cr.main([f"--parts=[{tmp_path / 'a'},{tmp_path / 'b'}]"])
    assert json.dumps(rows) == json.dumps(cr.summarize(POINTS))  # (NaN cells compare equal as text)
    assert "| 1 | all | 3 | 2 |" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="seed 5 branch step 0 is in both"):
        cr.main([f"--parts=[{tmp_path / 'a'},{tmp_path / 'c'}]"])
    with pytest.raises(SystemExit, match="not found"):
        cr.main([f"--parts=[{tmp_path / 'none'}]"])


def test_envs_copy_env_0_until_the_branch_then_each_executes_its_own_scored_chunk(fm_checkpoint):
    cfg = FlowMPCConfig(fm_policy_path=str(fm_checkpoint(state_dim=D_S, with_camera=False)), device="cpu",
                        hidden_dim=32, num_layers=1, num_q=2, num_fm_samples=K, push_to_hub=False)
    flowmpc = FlowMPCPolicy(cfg).eval()
    n, hf, a_dim = flowmpc.fm_config.n_action_steps, flowmpc.fm_config.horizon, 4
    calls = []

    def chunks(batch, num_samples, generator=None, z_viz=None):  # chunk j of row b, call c: (100c+10b+j)/1000
        b = batch[OBS_STATE].shape[0]
        calls.append((b, num_samples))
        base = torch.arange(b)[:, None] * 10 + torch.arange(num_samples)[None] + 100 * len(calls)  # (b, S)
        return base[..., None, None].div(1000).expand(b, num_samples, hf, a_dim).clone()  # (b, S, Hf, A)

    flowmpc.fm.sample_action_chunks = chunks
    flowmpc.world_model.reward = lambda z, a: 200.0 - 1000 * a[..., 0]  # toy reward logit: falls with a_0
    flowmpc.world_model.q = lambda z, a: torch.stack([a[..., 0], a[..., 0] + 1])  # toy Q: min = a[0]
    flowmpc.world_model.pi = lambda z: torch.zeros(*z.shape[:-1], a_dim)  # so Q(z', pi(z')) = 0 in J
    policy = cr.BranchingFM(flowmpc, branch_step=n, score_lengths=[1], generator=torch.Generator(),
                            score_q=True)
    obs = {OBS_STATE: torch.zeros(K, D_S)}
    actions = torch.stack([policy.select_action(obs) for _ in range(3 * n)])  # (3n, K, A)
    assert calls == [(1, 1), (1, K), (K, 1)]  # env 0's chunk, the K proposals, then each env's own
    assert torch.equal(actions[:n], torch.full((n, K, a_dim), 0.1))  # every env copies env 0's chunk
    assert torch.equal(actions[n:2 * n, :, 0], (200.0 + torch.arange(K))[None].expand(n, K) / 1000)  # chunk k
    assert torch.equal(actions[2 * n:, :, 0], (300.0 + 10 * torch.arange(K))[None].expand(n, K) / 1000)
    # rerank's J over one action: sigmoid(reward logit) + Q (zero) of each proposal
    torch.testing.assert_close(policy.scores[1], torch.sigmoid(-torch.arange(K).float()), atol=1e-6, rtol=0)
    # Q_min(x, a_0) of each proposal's first action: its first entry
    torch.testing.assert_close(policy.scores["q"], (200.0 + torch.arange(K)) / 1000, atol=1e-6, rtol=0)
    # consensus over the n executed actions: chunk k is |k - j| / 1000 per entry (n x A) from chunk j
    gaps = (torch.arange(K)[:, None] - torch.arange(K)[None]).abs().sum(1).float()  # (K,)
    expected = -gaps * (n * a_dim) ** 0.5 / 1000  # (K,)
    torch.testing.assert_close(policy.scores["consensus"], expected, atol=1e-6, rtol=0)
    assert policy.spread == 0.0
    assert torch.equal(policy.sample["proposals"], ((200.0 + torch.arange(K)) / 1000)[:, None, None].expand(
        K, hf, a_dim))  # the K chunks the outcomes belong to, as proposed (K, Hf, A)
    assert policy.sample["x"].shape == (flowmpc.x_dim,)
    policy.reset()
    assert (policy.t, policy.scores, len(policy.queue)) == (0, {}, 0)
    with pytest.raises(ValueError, match="chunk boundary"):
        cr.BranchingFM(flowmpc, branch_step=n + 1, score_lengths=[1], generator=torch.Generator())


@pytest.mark.slow
def test_branched_rollouts_on_real_maniskill(fm_checkpoint, tmp_path):
    """The script end to end on the CPU sim (state obs, 8-step episodes, 3 chunks): identical envs up to the
    branch, one outcome and one J per chunk, the JSON and the chunks written, and scored again offline."""
    cfg, ckpt = save_flowmpc_checkpoint(fm_checkpoint, 42, tmp_path / "flowmpc", num_fm_samples=K)
    out = tmp_path / "out"
    rows = cr.main([f"--policy_path={ckpt}", "--env.obs_mode=state", "--env.episode_length=8", "--seed=3",
                    "--n_seeds=1", f"--num_chunks={K}", "--branch_steps=[4]", "--score_lengths=[1]",
                    f"--output_dir={out}"])
    points = json.loads((out / "chunk_ranking.json").read_text())["points"]
    assert [(p["seed"], p["t"], p["spread"], len(p["end"]), len(p["scores"]["1"]), len(p["scores"]["q"]))
            for p in points] == [(3, 4, 0.0, K, K, K)]
    assert [(r["score"], r["t"], r["points"]) for r in rows] == [
        ("1", 4, 1), ("1", "all", 1), ("q", 4, 1), ("q", "all", 1), ("consensus", 4, 1),
        ("consensus", "all", 1)]
    samples = load_file(out / cr.SAMPLES)  # the tensors a chunk scorer is trained on, one row per point
    assert {k: tuple(v.shape) for k, v in samples.items()} == {
        "x": (1, 42), "proposals": (1, K, cfg.fm_config["horizon"], 4), "end": (1, K), "seed": (1,),
        "t": (1,)}
    assert samples["end"].tolist() == [points[0]["end"]] and samples["t"].tolist() == [4]
    # scored again offline from the saved chunks by the same world model: the same rankings exactly
    args = [f"--policy_path={ckpt}", "--env.obs_mode=state", "--score_lengths=[1]", f"--rescore=[{out}]"]
    again = cr.rescore_points(parse_cli(cr.ChunkRankingConfig, args))
    assert [(p["seed"], p["t"], p["end"], p["scores"]) for p in again] == [
        (p["seed"], p["t"], p["end"], p["scores"]) for p in points]
    assert json.dumps(cr.main(args)) == json.dumps(rows)
    with pytest.raises(SystemExit, match="is in both"):
        cr.main([f"--policy_path={ckpt}", "--env.obs_mode=state", f"--rescore=[{out},{out}]"])
    with pytest.raises(SystemExit, match="branch_samples.safetensors not found"):
        cr.main([f"--policy_path={ckpt}", "--env.obs_mode=state", f"--rescore=[{tmp_path}]"])
