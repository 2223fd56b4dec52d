"""benchmarks/camera_fm_probe.py: the probe, the latent spread and the image-reliance check (exact)."""


import pytest
import torch
from conftest import ACTION_DIM, CAM, IMG, fm_config, load_benchmark

from lerobot_flowmpc.policies.flow_matching.modeling_flow_matching import FlowMatchingPolicy

probe = load_benchmark("camera_fm_probe.py")

torch.set_num_threads(1)


def test_linear_probe_recovers_a_linear_target_and_finds_nothing_in_noise():
    g = torch.Generator().manual_seed(0)
    z = torch.randn(200, 6, generator=g, dtype=torch.float64)
    y = torch.stack([z[:, 0] * 2 - z[:, 3] + 0.5, torch.randn(200, generator=g, dtype=torch.float64)], 1)
    fit = torch.arange(200) < 150
    r2 = probe.linear_probe(z, y, fit, ridge=0.0)
    assert r2[0].item() == pytest.approx(1.0, abs=1e-12)  # y0 is exactly linear in z
    assert r2[1].item() < 0.1  # independent noise: nothing to find


def test_latent_spread_counts_dead_dimensions():
    z = torch.tensor([[0.0, 1.0, 0.0], [0.0, 3.0, 2.0]])
    std, dead = probe.latent_spread(z)
    assert dead == 1
    assert std == pytest.approx((0.0 + 2 ** 0.5 + 2 ** 0.5) / 3)


def _batch(seed: int = 1) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {"observation.state": torch.randn(5, 2, 3, generator=g),
            CAM: torch.randn(5, 2, 3, IMG, IMG, generator=g),
            "action": torch.rand(5, 4, ACTION_DIM, generator=g) * 2 - 1}


def test_image_reliance_is_equal_exactly_when_the_encoder_ignores_the_image():
    torch.manual_seed(0)
    policy = FlowMatchingPolicy(fm_config(state_dim=3, with_camera=True)).eval()
    own, mean_image = probe.executed_action_errors(policy, _batch(), seed=0)
    assert own != mean_image  # a fresh encoder's latent depends on the image
    out = policy.rgb_encoder[0].out
    torch.nn.init.zeros_(out.weight)
    torch.nn.init.zeros_(out.bias)  # z_viz = relu(0) = 0 for every image
    own, mean_image = probe.executed_action_errors(policy, _batch(), seed=0)
    assert own == mean_image
