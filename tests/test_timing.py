"""The benchmarks' timing and FLOP counting (lerobot_flowmpc.timing), with answers counted by hand."""

import pytest
import torch
from torch import nn

from lerobot_flowmpc.layers import EnsembleLinear
from lerobot_flowmpc.policies.flowmpc.planner import PlannerConfig
from lerobot_flowmpc.policies.flowmpc.world_model import StateWorldModel
from lerobot_flowmpc.timing import linear_macs, plan_flops, timeit

CPU = torch.device("cpu")


def test_linear_macs_counts_linear_and_ensemble_weights_only():
    net = nn.Sequential(nn.Linear(3, 4), nn.LayerNorm(4), nn.Mish(), nn.Linear(4, 2))
    assert linear_macs(net) == 3 * 4 + 4 * 2
    assert linear_macs(EnsembleLinear(5, 3, 7)) == 5 * 3 * 7


def test_plan_flops_is_encode_once_plus_iterations_times_samples_times_the_step():
    wm = StateWorldModel(x_dim=6, action_dim=2, hidden_dim=8, num_layers=2, num_q=3, gamma=0.9, tau=0.01,
                         rho=0.5)
    cfg = PlannerConfig(horizon=3, num_samples=16, num_elites=4, iterations=2)
    reward, dynamics = 8 * 8 + 8 * 8 + 8 * 1, 8 * 8 + 8 * 8 + 8 * 6  # [x, a] (8) -> 8 -> 8 -> 1 or x (6)
    pi, q = 6 * 8 + 8 * 8 + 8 * 2, 3 * (8 * 8 + 8 * 8 + 8 * 1)  # x -> 8 -> 8 -> a; 3 Q heads like the reward
    assert plan_flops(wm, cfg) == 2 * 2 * 16 * (3 * (reward + dynamics) + pi + q) == 94208


def test_timeit_returns_the_median_call_after_untimed_warmup_calls(monkeypatch):
    calls = []
    seconds = iter([0.0, 0.0, 5.0, 1.0, 2.0])  # warm-up calls get the first two: never timed
    clock = {"t": 0.0}

    def fn():
        calls.append(1)
        clock["t"] += next(seconds)

    monkeypatch.setattr("lerobot_flowmpc.timing.time.perf_counter", lambda: clock["t"])
    assert timeit(fn, CPU, reps=3, warmup=2) == 2.0  # median of 5, 1, 2
    monkeypatch.undo()
    assert len(calls) == 5
    with pytest.raises(ValueError, match="reps=0"):
        timeit(fn, CPU, reps=0)
