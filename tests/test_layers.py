"""The shared MLP builder and its batched ensemble keep both models' layer order, initialisation and
state_dict keys exactly."""

import numpy as np
import pytest
import torch
from torch import nn

from lerobot_flowmpc.experts.sac import SACAgent, SACConfig
from lerobot_flowmpc.layers import MLPEnsemble, lerp_parameters_, mlp
from lerobot_flowmpc.policies.flowmpc.world_model import LatentWorldModel, SimNorm, StateWorldModel

KW = dict(num_q=2, gamma=0.9, tau=0.1, rho=0.5)


def _same_module(built: nn.Sequential, reference: nn.Sequential) -> None:
    """Same keys in the same order, equal tensors, equal outputs on a fixed input (atol=0)."""
    sd, ref = built.state_dict(), reference.state_dict()
    assert list(sd) == list(ref)
    for k in ref:
        assert torch.equal(sd[k], ref[k]), k
    assert [type(m) for m in built] == [type(m) for m in reference]
    x = torch.randn(5, 3, reference[0].in_features, generator=torch.Generator().manual_seed(7))
    torch.testing.assert_close(built(x), reference(x), atol=0, rtol=0)


def test_mlp_relu_layout_of_the_sac_actor():
    torch.manual_seed(0)
    built = mlp(6, (16, 8), 4)
    torch.manual_seed(0)
    reference = nn.Sequential(nn.Linear(6, 16), nn.ReLU(), nn.Linear(16, 8), nn.ReLU(), nn.Linear(8, 4))
    _same_module(built, reference)


def test_mlp_layernorm_mish_layout_of_the_world_model():
    torch.manual_seed(0)
    built = mlp(6, [16, 16], 8, nn.Mish, layer_norm=True, out_act=SimNorm(4))
    torch.manual_seed(0)
    reference = nn.Sequential(nn.Linear(6, 16), nn.LayerNorm(16), nn.Mish(), nn.Linear(16, 16),
                              nn.LayerNorm(16), nn.Mish(), nn.Linear(16, 8), SimNorm(4))
    for m in (built, reference):  # non-trivial LayerNorm affine parameters, drawn in the same order
        torch.manual_seed(1)
        for norm in (mod for mod in m if isinstance(mod, nn.LayerNorm)):
            nn.init.normal_(norm.weight)
            nn.init.normal_(norm.bias)
    _same_module(built, reference)


def test_mlp_without_hidden_layers_is_rejected():
    with pytest.raises(ValueError, match=r"at least one hidden layer, got hidden_dims=\[\]; pass num_layers"):
        mlp(3, [], 2)
    with pytest.raises(ValueError, match="at least one hidden layer"):
        StateWorldModel(4, 2, hidden_dim=8, num_layers=0, **KW)


def _linear_ln(prefix: str, indices: list[int]) -> list[str]:
    return [f"{prefix}.{i}.{p}" for i in indices for p in ("weight", "bias")]


def test_mlp_ensemble_of_relu_mlps_equals_each_member():
    torch.manual_seed(0)
    nets = [mlp(6, (16, 8), 3) for _ in range(3)]
    ens = MLPEnsemble.from_mlps(nets)
    assert [type(m) for m in ens][1::2] == [nn.ReLU, nn.ReLU]
    x = torch.randn(2, 5, 6)
    out = ens(x)  # (3, 2, 5, 3)
    assert out.shape == (3, 2, 5, 3)
    for i, net in enumerate(nets):
        torch.testing.assert_close(out[i], net(x), atol=1e-6, rtol=1e-6)
    no_hidden = r"MLPEnsemble needs at least one hidden layer, got hidden_dims=\[\]"
    with pytest.raises(ValueError, match=no_hidden):
        MLPEnsemble(2, 3, [], 1)


def test_checkpoint_keys_of_both_models_are_unchanged():
    """The SAC checkpoints written before the shared builders existed load into these models (same key names);
    the world model's Q heads use the MLPEnsemble layout (earlier checkpoints are upgraded on load:
    tests/test_world_model.py)."""
    agent = SACAgent(SACConfig(hidden_dims=(8,), num_q=2), 3, 2, -np.ones(2), np.ones(2))
    assert list(agent.state_dict()) == [
        "log_alpha", "obs_rms.mean", "obs_rms.var", "obs_rms.count",
        "actor.action_scale", "actor.action_bias",
        *_linear_ln("actor.net", [0, 2]), *_linear_ln("critic.net", [0, 1, 3]),
        *_linear_ln("critic_target.net", [0, 1, 3]),
    ]
    heads = [*_linear_ln("_reward", [0, 1, 3]), *_linear_ln("_pi", [0, 1, 3]),
             *_linear_ln("_q", [0, 1, 3]), *_linear_ln("_q_target", [0, 1, 3])]
    state = StateWorldModel(4, 2, hidden_dim=8, num_layers=1, **KW)
    assert list(state.state_dict()) == [*heads, *_linear_ln("_dynamics", [0, 1, 3])]
    latent = LatentWorldModel(4, 2, hidden_dim=8, num_layers=1, latent_dim=8, simnorm_dim=4, **KW)
    assert list(latent.state_dict()) == [*heads, *_linear_ln("_encoder", [0, 1, 3]),
                                         *_linear_ln("_encoder_target", [0, 1, 3]),
                                         *_linear_ln("_dynamics", [0, 1, 3])]


def constant_linear(value: float) -> nn.Linear:
    """nn.Linear(2, 1) with every weight and bias equal to ``value``."""
    layer = nn.Linear(2, 1)
    nn.init.constant_(layer.weight, value)
    nn.init.constant_(layer.bias, value)
    return layer


def test_lerp_parameters_moves_each_parameter_by_the_weight():
    target, source = constant_linear(1.0), constant_linear(5.0)
    lerp_parameters_(target, source, 0.25)
    assert target.weight.tolist() == [[2.0, 2.0]] and target.bias.tolist() == [2.0]  # 1 + 0.25 * (5 - 1)
    assert source.weight.tolist() == [[5.0, 5.0]]
