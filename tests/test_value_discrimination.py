"""benchmarks/value_discrimination.py: frame selection and the batched scoring against a plain loop."""

import json

import numpy as np
import pytest
import torch
from conftest import load_benchmark

from lerobot_flowmpc.online.replay import ReplayBuffer
from lerobot_flowmpc.policies.flowmpc.configuration_flowmpc import FlowMPCConfig
from lerobot_flowmpc.policies.flowmpc.modeling_flowmpc import FlowMPCPolicy

vd = load_benchmark("value_discrimination.py")

D_S, ACTION_DIM = 7, 4


def test_frames_at_skips_episodes_too_short():
    bounds = np.array([[0, 3], [3, 8], [8, 10]])
    rows, idx = vd.frames_at(bounds, 0)
    assert rows.tolist() == [0, 1, 2] and idx.tolist() == [0, 3, 8]
    rows, idx = vd.frames_at(bounds, 2)
    assert rows.tolist() == [0, 1] and idx.tolist() == [2, 5]
    assert vd.frames_at(bounds, 5)[0].tolist() == []


def _replay(lengths, successes, seed=0) -> ReplayBuffer:
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(["observation.state", "action", "next.reward", "next.done", "next.success"])
    for i, (n, ok) in enumerate(zip(lengths, successes, strict=True)):
        succ = np.zeros(n, dtype=bool)
        succ[-1] = ok
        buf.add_episode({"observation.state": rng.normal(size=(n, D_S)).astype(np.float32),
                         "action": rng.uniform(-1, 1, size=(n, ACTION_DIM)).astype(np.float32),
                         "next.reward": succ.astype(np.float32), "next.done": succ, "next.success": succ},
                        expert=i == 0)
    return buf


def test_score_replay_equals_a_plain_loop(fm_checkpoint):
    torch.manual_seed(0)
    policy = FlowMPCPolicy(FlowMPCConfig(fm_policy_path=str(fm_checkpoint(state_dim=D_S)), device="cpu",
                                         hidden_dim=32, num_layers=1, num_q=3, push_to_hub=False)).eval()
    replay = _replay([5, 6, 3, 6, 5], [True, True, False, False, True])  # episode 0 is the expert one
    rows = vd.score_replay(policy, lambda b: b, replay, 1, [0, 3, 5])
    wm = policy.world_model
    for row in rows:
        v, qa, lab = [], [], []
        for s, end in replay.episode_bounds[1:]:
            if end - s <= row["t"]:
                continue
            x = torch.from_numpy(replay.column("observation.state")[s + row["t"]])[None]  # (1, D_S)
            a = torch.from_numpy(replay.column("action")[s + row["t"]])[None]  # (1, A)
            v.append(min(wm.q(x, wm.pi(x))[i, 0].item() for i in range(3)))
            qa.append(min(wm.q(x, a)[i, 0].item() for i in range(3)))
            lab.append(bool(replay.column("next.success")[end - 1]))
        v, qa, lab = np.array(v), np.array(qa), np.array(lab)
        assert (row["episodes"], row["successes"]) == (len(lab), int(lab.sum()))
        assert row["v_success"] == pytest.approx(v[lab].mean(), rel=1e-5)
        assert row["v_fail"] == pytest.approx(v[~lab].mean(), rel=1e-5)
        assert (row["auc_v"], row["auc_qa"]) == (vd.auc(v, lab), vd.auc(qa, lab))
    assert [(r["t"], r["episodes"]) for r in rows] == [(0, 4), (3, 3), (5, 2)]  # shorter episodes drop out


def test_first_episode_from_the_checkpoint_and_one_line_errors(tmp_path, capsys):
    ckpt = tmp_path / "004000"
    (ckpt / "training_state").mkdir(parents=True)
    (ckpt / "training_state" / "online_state.json").write_text(json.dumps({"episodes": 80}))
    assert vd.default_first_episode(str(ckpt / "pretrained_model"), 200) == 280
    with pytest.raises(SystemExit, match="pass --first_episode"):
        vd.default_first_episode(str(tmp_path / "x" / "pretrained_model"), 200)
    for argv, message in (([], "pass --policy_path="), (["--policy_path=a", "--replay=b", "--steps=[-1]"],
                                                          "steps must be >= 0, got [-1]; fix --steps")):
        with pytest.raises(SystemExit):
            vd.main(argv)
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0]
