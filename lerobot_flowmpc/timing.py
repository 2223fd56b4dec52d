"""Timing and FLOP counting shared by the benchmark scripts (``benchmarks/``): median wall time per call with
the device synchronised, the measured matmul peak, and FLOPs of a planning call counted from layer sizes."""

from __future__ import annotations

import time
from collections.abc import Callable

import torch
from torch import nn

from lerobot_flowmpc.layers import EnsembleLinear


def sync(device: torch.device) -> None:
    """Wait for the device's queued work (CUDA kernels run asynchronously; the CPU needs nothing)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timeit(fn: Callable[[], object], device: torch.device, reps: int, warmup: int = 2) -> float:
    """Median seconds per call of ``fn`` over ``reps`` calls, after ``warmup`` untimed ones."""
    if reps < 1:
        raise ValueError(f"reps={reps}: must be >= 1 to time anything")
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        sync(device)
        t0 = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - t0)
    return sorted(times)[len(times) // 2]


def matmul_peak(device: torch.device, n: int = 1024, reps: int = 20) -> float:
    """Measured fp32 GFLOP/s of an n x n matmul."""
    a, b = torch.randn(n, n, device=device), torch.randn(n, n, device=device)
    seconds = timeit(lambda: a @ b, device, reps, warmup=3)
    return 2 * n**3 / seconds / 1e9


def linear_macs(module: nn.Module) -> int:
    """Multiply-accumulates of one forward pass of one sample through every Linear / Q-ensemble layer."""
    total = 0
    for m in module.modules():
        if isinstance(m, nn.Linear):
            total += m.in_features * m.out_features
        elif isinstance(m, EnsembleLinear):
            total += m.weight.numel()  # num * d_in * d_out
    return total


def plan_flops(wm: nn.Module, cfg) -> int:
    """FLOPs (2 x MACs) of one planning call per env (``cfg``: a ``PlannerConfig``): encode once, then per
    iteration K samples x H steps of (reward + dynamics) and the terminal pi + Q ensemble."""
    enc = linear_macs(wm._encoder) if hasattr(wm, "_encoder") else 0
    step = linear_macs(wm._reward) + linear_macs(wm._dynamics)
    term = linear_macs(wm._pi) + linear_macs(wm._q)
    return 2 * (enc + cfg.iterations * cfg.num_samples * (cfg.horizon * step + term))
