"""Paper metrics (anytime/end success, Wilson CIs) on hand-made episodes, and a short real evaluation."""

from statistics import NormalDist

import numpy as np
import pytest
import torch

from lerobot_flowmpc.eval.metrics import (
    EpisodeResult,
    aggregate,
    auc,
    episodes_from_rollout,
    markdown_table,
    wilson_interval,
)

Z = NormalDist().inv_cdf(0.975)


@pytest.mark.parametrize("k,n", [(0, 10), (5, 10), (8, 10), (10, 10), (97, 100), (1, 3)])
def test_wilson_bounds_are_roots_of_the_score_equation(k, n):
    low, high = wilson_interval(k, n)
    p_hat = k / n
    for p in (low, high):
        # (p_hat - p)^2 = z^2 p (1 - p) / n at both bounds
        assert (p_hat - p) ** 2 == pytest.approx(Z * Z * p * (1 - p) / n, abs=1e-12)
    assert 0.0 <= low <= p_hat <= high <= 1.0


def test_wilson_closed_forms_and_published_values():
    # k = 0: [0, z^2 / (n + z^2)];  k = n: [n / (n + z^2), 1]
    assert wilson_interval(0, 10) == (0.0, pytest.approx(Z * Z / (10 + Z * Z), abs=1e-15))
    assert wilson_interval(10, 10) == (pytest.approx(10 / (10 + Z * Z), abs=1e-15), 1.0)
    # Standard tabulated Wilson 95% intervals (z = 1.96): 5/10 -> [0.2366, 0.7634], 8/10 -> [0.4902, 0.9433]
    assert wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert wilson_interval(8, 10) == pytest.approx((0.4902, 0.9433), abs=1e-4)
    # Symmetry: the interval of k/n mirrors that of (n-k)/n.
    lo, hi = wilson_interval(3, 17)
    lo2, hi2 = wilson_interval(14, 17)
    assert (lo, hi) == pytest.approx((1 - hi2, 1 - lo2), abs=1e-15)


def test_wilson_bad_input():
    with pytest.raises(ValueError, match="n >= 1"):
        wilson_interval(0, 0)
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(4, 3)


def _rollout():
    # 4 episodes, 5 steps. Terminations ignored for episodes 0-2 (done only at the last step);
    # episode 3 terminates at step 2, and what follows its done must be ignored.
    success = torch.tensor(
        [
            [0, 1, 1, 0, 0],  # succeeded mid-episode, lost it: anytime yes, end no
            [0, 0, 0, 0, 1],  # success only at the last step: both
            [0, 0, 0, 0, 0],  # never
            [0, 0, 0, 1, 1],  # success only after its done at step 2: neither
        ],
        dtype=torch.bool,
    )
    done = torch.tensor(
        [[0, 0, 0, 0, 1], [0, 0, 0, 0, 1], [0, 0, 0, 0, 1], [0, 0, 1, 1, 1]], dtype=torch.bool
    )
    reward = success.float()
    return {"success": success, "done": done, "reward": reward, "action": torch.zeros(4, 5, 2)}


def test_episodes_from_rollout_anytime_end_exact():
    data = _rollout()
    before = {k: v.clone() for k, v in data.items()}
    eps = episodes_from_rollout(data, seeds=[10, 11, 12, 13])
    assert [(e.anytime, e.end) for e in eps] == [(True, False), (True, True), (False, False), (False, False)]
    assert [e.length for e in eps] == [5, 5, 5, 3]
    assert [e.sum_reward for e in eps] == [2.0, 1.0, 0.0, 0.0]
    assert [e.seed for e in eps] == [10, 11, 12, 13]
    assert all(torch.equal(before[k], data[k]) for k in data)  # caller's data untouched


def test_aggregate_and_table_exact():
    eps = [EpisodeResult(i, anytime=i < 7, end=i < 4, sum_reward=float(i), length=50) for i in range(10)]
    agg = aggregate(eps)
    assert agg["n_episodes"] == 10
    assert agg["anytime"]["rate"] == 0.7 and agg["anytime"]["successes"] == 7
    assert agg["end"]["rate"] == 0.4 and agg["end"]["successes"] == 4
    assert (agg["anytime"]["ci_low"], agg["anytime"]["ci_high"]) == wilson_interval(7, 10)
    assert (agg["end"]["ci_low"], agg["end"]["ci_high"]) == wilson_interval(4, 10)
    assert agg["avg_sum_reward"] == 4.5
    table = markdown_table({"fm": agg})
    lo, hi = wilson_interval(4, 10)
    assert f"| fm | 10 | 40.0 [{100 * lo:.1f}, {100 * hi:.1f}] |" in table
    with pytest.raises(ValueError, match="at least one episode"):
        aggregate([])


def test_results_md_pairs_every_policy_with_each_baseline(tmp_path):
    from lerobot_flowmpc.eval.metrics import episodes_to_json
    from lerobot_flowmpc.eval.outputs import write_outputs

    ends = {"FM": [1, 0, 0, 1], "control": [1, 1, 0, 0], "planner": [1, 1, 1, 0]}
    results = {}
    for label, end in ends.items():
        eps = [EpisodeResult(s, anytime=bool(e), end=bool(e), sum_reward=float(e), length=5)
               for s, e in enumerate(end)]
        results[label] = {**aggregate(eps), "episodes": episodes_to_json(eps)}
    write_outputs(tmp_path / "default", results, None, {})
    write_outputs(tmp_path / "both", results, None, {}, baselines=["FM", "control"])
    default = (tmp_path / "default" / "results.md").read_text()
    both = (tmp_path / "both" / "results.md").read_text()
    assert "| vs FM |" in default and "| vs control |" not in default
    # planner vs FM: only it wins seeds 1, 2, only FM seed 3; vs control: only it wins seed 2
    assert "| planner | 4 | end | 2 | 3 | 1 | 2 | 1 |" in both
    assert "| planner | 4 | end | 2 | 3 | 0 | 1 | 1 |" in both
    assert "| vs control |" in both and both.count("| control | 4 | end |") == 1  # control vs FM only


def test_seed_count_mismatch():
    with pytest.raises(ValueError, match="seeds"):
        episodes_from_rollout(_rollout(), seeds=[1, 2])


def _save_random_act_checkpoint(out_dir, env_cfg, seed):
    """An untrained (but real, LeRobot-format) ACT checkpoint: any LeRobot policy type must evaluate."""
    from lerobot.policies import make_policy, make_pre_post_processors
    from lerobot.policies.act.configuration_act import ACTConfig

    torch.manual_seed(seed)
    cfg = ACTConfig(dim_model=32, n_heads=2, dim_feedforward=64, n_encoder_layers=1, n_decoder_layers=1,
                    chunk_size=5, n_action_steps=5, use_vae=False, device="cpu", push_to_hub=False)
    policy = make_policy(cfg, env_cfg=env_cfg)
    d_s, d_a = env_cfg.agent_pos_dim, env_cfg.action_dim
    stats = {
        "observation.state": {"mean": torch.zeros(d_s), "std": torch.ones(d_s)},
        "observation.environment_state": {"mean": torch.zeros(d_s), "std": torch.ones(d_s)},
        "action": {"mean": torch.zeros(d_a), "std": torch.ones(d_a)},
    }
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    for obj in (policy, pre, post):
        obj.save_pretrained(out_dir)


@pytest.mark.slow
def test_real_evaluation_of_two_checkpoints_and_curves(tmp_path):
    """flowmpc-eval on real ManiSkill (CPU): two checkpoints + a checkpoints/ curve -> JSON, table, PNGs."""
    import json
    import os
    import subprocess
    import sys

    from lerobot_flowmpc.envs.configuration_maniskill import ManiSkillEnvConfig

    env_cfg = ManiSkillEnvConfig(obs_mode="state", privileged_state=True, episode_length=8, sim_backend="cpu")
    a, b = tmp_path / "a", tmp_path / "b"
    _save_random_act_checkpoint(a, env_cfg, 0)
    _save_random_act_checkpoint(b, env_cfg, 1)
    train = tmp_path / "train_run"
    for step, src in ((100, a), (200, b)):
        (train / "checkpoints" / f"{step:06d}").mkdir(parents=True)
        os.symlink(src, train / "checkpoints" / f"{step:06d}" / "pretrained_model")
    os.symlink("000200", train / "checkpoints" / "last")  # lerobot-train's link must be skipped
    out = tmp_path / "eval"
    cmd = [
        sys.executable, "-m", "lerobot_flowmpc.eval.cli",
        "--env.type=maniskill", "--env.obs_mode=state", "--env.privileged_state=true",
        "--env.episode_length=8", "--env.sim_backend=cpu",
        f"--policy.path={a}", "--label=A", f"--policy.path={b}", "--label=B",
        f"--train_dir={train}", "--n_episodes=3", "--batch_size=2", "--seed=7", f"--output_dir={out}",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert sorted(p.name for p in out.iterdir()) == [
        "comparison.png", "curves.json", "curves.png", "results.json", "results.md"
    ]
    for png in ("comparison.png", "curves.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    res = json.loads((out / "results.json").read_text())["results"]
    assert list(res) == ["A", "B"]
    for agg in res.values():
        eps = agg["episodes"]
        assert [e["seed"] for e in eps] == [7, 8, 9]  # same fixed seeds for every checkpoint
        assert all(e["length"] == 8 for e in eps)  # terminations ignored: full-length episodes
        for metric in ("anytime", "end"):
            k = sum(e[metric] for e in eps)
            assert agg[metric]["successes"] == k
            assert (agg[metric]["ci_low"], agg[metric]["ci_high"]) == pytest.approx(wilson_interval(k, 3))
        assert all(e["anytime"] or not e["end"] for e in eps)  # end success implies anytime success
    md = (out / "results.md").read_text()
    assert "| A | 3 |" in md and "| B | 3 |" in md and "train_run @ 100" in md and "train_run @ 200" in md
    curves = json.loads((out / "curves.json").read_text())
    assert [p["step"] for p in curves["train_run"]] == [100, 200]
    # Refuses to overwrite results it already wrote, and leaves them intact.
    from lerobot_flowmpc.eval.outputs import write_outputs

    before = (out / "results.json").read_bytes()
    with pytest.raises(SystemExit, match="not empty"):
        write_outputs(out, {}, None, {})
    assert (out / "results.json").read_bytes() == before
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".eval.tmp")] == []


def test_paired_sign_test_exact_values():
    from lerobot_flowmpc.eval.metrics import paired_sign_test

    a = [False] * 6 + [True] * 4
    b = [True] * 6 + [True] * 4
    t = paired_sign_test(a, b)  # 6 discordant pairs, all for b: p = 2 / 2^6
    assert (t["only_a"], t["only_b"]) == (0, 6) and t["p_value"] == 2 / 64
    t = paired_sign_test([True, True, False, False], [False, False, True, True])
    assert (t["only_a"], t["only_b"], t["p_value"]) == (2, 2, 1.0)
    # 3 vs 9 of 12 discordant: p = 2 * (1 + 12 + 66 + 220) / 4096
    t = paired_sign_test([True] * 3 + [False] * 9, [False] * 3 + [True] * 9)
    assert t["p_value"] == 2 * 299 / 4096
    assert paired_sign_test([], [])["p_value"] == 1.0
    with pytest.raises(ValueError, match="same episodes"):
        paired_sign_test([True], [True, False])


def test_evaluate_namespace_console_script_and_library_imports():
    """``eval.evaluate`` re-exports each name from the one module defining it; ``flowmpc-eval`` runs the CLI's
    ``cli``; online training reaches evaluation through the library modules only, never the CLI."""
    import ast
    import importlib
    import tomllib
    from pathlib import Path

    from lerobot_flowmpc.eval import cli, evaluate
    from lerobot_flowmpc.policies.flowmpc.configuration_flowmpc import MODES

    homes = {
        "rollouts": ["Variant", "evaluate_policy", "evaluate_variants", "find_checkpoints", "load_policy",
                     "parse_env_config"],
        "outputs": ["config_metadata", "write_outputs"],
        "plots": ["plot_comparison", "plot_curves"],
        "config": ["PLANNER_MODES", "EvalConfig", "EvalPolicyConfig", "parse_eval_cli"],
        "cli": ["build_variants", "cli", "main"],
    }
    assert sorted(n for names in homes.values() for n in names) == sorted(evaluate.__all__)
    for module, names in homes.items():
        home = importlib.import_module(f"lerobot_flowmpc.eval.{module}")
        assert all(getattr(evaluate, n) is getattr(home, n) for n in names), module
    assert evaluate.PLANNER_MODES is MODES  # the policy config's list of modes, not a copy

    repo = Path(__file__).resolve().parents[1]
    scripts = tomllib.loads((repo / "pyproject.toml").read_text())["project"]["scripts"]
    module, attr = scripts["flowmpc-eval"].split(":")
    assert getattr(importlib.import_module(module), attr) is cli.cli

    def eval_imports(path: Path) -> set[str]:
        tree = ast.parse(path.read_text())
        found = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
        found |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        return {m for m in found if m.startswith("lerobot_flowmpc.eval")}

    library = {"lerobot_flowmpc.eval.rollouts", "lerobot_flowmpc.eval.metrics"}
    for path in [*(repo / "lerobot_flowmpc" / "online").glob("*.py"),
                 repo / "lerobot_flowmpc/eval/rollouts.py"]:
        assert eval_imports(path) <= library, path.name


def test_auc_exact_values():
    label = np.array([False, False, True, True])
    assert auc(np.array([0.1, 0.2, 0.3, 0.4]), label) == 1.0
    assert auc(np.array([0.4, 0.3, 0.2, 0.1]), label) == 0.0
    assert auc(np.ones(4), label) == 0.5  # all tied
    assert auc(np.array([0.1, 0.4, 0.35, 0.8]), label) == 0.75  # 3 of the 4 pairs ordered
    assert auc(np.array([0.1, 0.4, 0.4, 0.8]), label) == 0.875  # one tie counts half
    assert np.isnan(auc(np.ones(2), np.array([True, True])))


@pytest.mark.slow
def test_checkpoints_sharing_one_evaluation_get_the_episodes_each_gets_first(tmp_path, fm_checkpoint):
    """What evaluate_in_processes relies on when policies share a flowmpc-eval: each checkpoint starts from
    set_seed(seed) on the same env, so a stochastic planner evaluated after the FM and after itself gives the
    same episodes (ManiSkill's shaped reward makes their returns differ from one episode to the next)."""
    import json
    import os
    import subprocess
    import sys

    from conftest import save_flowmpc_checkpoint

    _, planner = save_flowmpc_checkpoint(fm_checkpoint, 42, tmp_path / "flowmpc", num_samples=32,
                                         num_fm_samples=4, iterations=2, num_elites=8)
    fm = fm_checkpoint(state_dim=42, with_camera=False)
    out = tmp_path / "eval"
    cmd = [sys.executable, "-m", "lerobot_flowmpc.eval.cli", "--env.type=maniskill", "--env.obs_mode=state",
           "--env.episode_length=8", "--env.sim_backend=cpu", "--env.reward_mode=normalized_dense",
           f"--policy.path={fm}", "--label=FM", f"--policy.path={planner}", "--label=P1",
           f"--policy.path={planner}", "--label=P2", "--n_episodes=2", "--batch_size=2", "--seed=11",
           f"--output_dir={out}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env={**os.environ,
                                                                                 "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads((out / "results.json").read_text())["results"]
    returns = {label: [e["sum_reward"] for e in res[label]["episodes"]] for label in res}
    assert returns["P1"] == returns["P2"] and len(set(returns["P1"])) == 2  # bit for bit, and not constant
    assert returns["FM"] != returns["P1"]  # the planner acts otherwise than the FM it wraps
