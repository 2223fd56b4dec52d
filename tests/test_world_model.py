"""World models: vectorised Q ensemble, TD targets, masks, losses, EMA, latent unroll."""

import pytest
import torch

from lerobot_flowmpc.layers import MLPEnsemble, mlp
from lerobot_flowmpc.policies.flowmpc.world_model import (
    LatentWorldModel,
    StateWorldModel,
)

KW = dict(num_q=3, gamma=0.9, tau=0.1, rho=0.5)


def test_q_ensemble_vectorised_equals_loop():
    torch.manual_seed(0)
    nets = [mlp(7, [16, 16], 1, torch.nn.Mish, layer_norm=True) for _ in range(4)]
    for net in nets:  # non-trivial LayerNorm affine parameters
        for m in net:
            if isinstance(m, torch.nn.LayerNorm):
                torch.nn.init.normal_(m.weight)
                torch.nn.init.normal_(m.bias)
    ens = MLPEnsemble.from_mlps(nets)
    x = torch.randn(5, 6, 7)
    loop = torch.stack([net(x).squeeze(-1) for net in nets])  # (Q, 5, 6)
    vec = ens(x).squeeze(-1)
    assert ens(x).shape == (4, 5, 6, 1)
    torch.testing.assert_close(vec, loop, atol=1e-6, rtol=1e-5)


def test_checkpoints_with_the_earlier_q_ensemble_layout_load_to_the_same_numbers():
    """A state dict saved before the Q heads were an MLPEnsemble (weights.<i> (Q, in, out), biases.<i>
    (Q, out), ln_weights.<i> / ln_biases.<i> (Q, H)) loads strictly, with the same Q values."""
    torch.manual_seed(0)
    wm = StateWorldModel(x_dim=5, action_dim=2, hidden_dim=8, num_layers=2, **KW)
    new = wm.state_dict()
    old = {k: v for k, v in new.items() if not k.startswith(("_q.", "_q_target."))}
    for net in ("_q", "_q_target"):
        for i in range(3):  # Linear i of 3 sits at module 3 i (Linear, LayerNorm, Mish per hidden layer)
            old[f"{net}.weights.{i}"] = new[f"{net}.{3 * i}.weight"]
            old[f"{net}.biases.{i}"] = new[f"{net}.{3 * i}.bias"].squeeze(1)
        for i in range(2):
            old[f"{net}.ln_weights.{i}"] = new[f"{net}.{3 * i + 1}.weight"].squeeze(1)
            old[f"{net}.ln_biases.{i}"] = new[f"{net}.{3 * i + 1}.bias"].squeeze(1)
    torch.manual_seed(1)
    loaded = StateWorldModel(x_dim=5, action_dim=2, hidden_dim=8, num_layers=2, **KW)
    loaded.load_state_dict(old, strict=True)
    z, a = torch.randn(4, 5), torch.rand(4, 2) * 2 - 1
    assert torch.equal(loaded.q(z, a), wm.q(z, a))
    assert torch.equal(loaded.q(z, a, target=True), wm.q(z, a, target=True))


def _hand_batch(x_dim=4, a_dim=2, b=3, t=1):
    torch.manual_seed(1)
    x = torch.randn(b, t + 1, x_dim)
    a = torch.rand(b, t, a_dim) * 2 - 1
    r = torch.tensor([[1.0], [0.0], [1.0]]).expand(b, t).contiguous()
    done = torch.tensor([[False], [True], [False]]).expand(b, t).contiguous()
    return x, a, r, done


@pytest.mark.parametrize("cls", [StateWorldModel, LatentWorldModel])
def test_td_target_uses_target_nets_and_pi_bc_and_stops_at_episode_end(cls):
    extra = {"latent_dim": 16} if cls is LatentWorldModel else {}
    wm = cls(4, 2, hidden_dim=16, num_layers=1, **KW, **extra)
    x, a, r, done = _hand_batch()
    with torch.no_grad():  # make online and target Q differ
        for p in wm._q.parameters():
            p.add_(1.0)
    y = wm.td_target(x[:, 1], r[:, 0], done[:, 0])
    z_next = wm.target_encode(x[:, 1])
    q_targ = wm.q(z_next, wm.pi(z_next), target=True).min(0).values  # min over all target heads
    expected = r[:, 0] + 0.9 * torch.tensor([1.0, 0.0, 1.0]) * q_targ
    torch.testing.assert_close(y, expected)
    assert y[1] == r[1, 0]  # done: no bootstrap
    q_online = wm.q(z_next, wm.pi(z_next)).min(0).values
    assert not torch.allclose(q_online, q_targ)  # the target nets, not the online ones, were used
    # A missing next observation (episode end inside the slice) also stops bootstrapping in the loss.
    nv = torch.tensor([[True], [True], [False]])
    _, masked = wm.loss(x, a, r, done, next_valid=nv)
    _, as_done = wm.loss(x, a, r, done | ~nv)  # the same TD targets as marking sample 2 done
    _, bootstrapped = wm.loss(x, a, r, done)
    assert masked["value_loss"] == as_done["value_loss"] != bootstrapped["value_loss"]
    y_masked = wm.td_target(x[:, 1], r[:, 0], done[:, 0] | ~nv[:, 0])
    assert y_masked[2] == r[2, 0]


def test_masked_transitions_do_not_change_loss():
    wm = StateWorldModel(4, 2, hidden_dim=16, num_layers=1, **KW)
    x, a, r, done = _hand_batch()
    nv = torch.tensor([[True], [True], [False]])
    l1, _ = wm.loss(x, a, r, done, next_valid=nv)
    x2 = x.clone()
    x2[2, 1] = 1e3  # the padded next state of sample 2 must not matter
    l2, _ = wm.loss(x2, a, r, done, next_valid=nv)
    assert l1.item() == l2.item()


def test_ema_update():
    wm = LatentWorldModel(4, 2, hidden_dim=16, num_layers=1, latent_dim=16, **KW)
    with torch.no_grad():
        for p in wm._q.parameters():
            p.add_(1.0)
    before = [p.clone() for p in wm._q_target.parameters()]
    wm.update()
    for p_t, p0, p in zip(wm._q_target.parameters(), before, wm._q.parameters(), strict=True):
        torch.testing.assert_close(p_t, 0.9 * p0 + 0.1 * p)
    assert all(not p.requires_grad for p in wm._q_target.parameters())


def test_latent_unroll_length_equals_horizon():
    wm = LatentWorldModel(4, 2, hidden_dim=16, num_layers=1, latent_dim=16, **KW)
    calls = []
    orig = wm.next
    wm.next = lambda z, a: (calls.append(1), orig(z, a))[1]
    h = 3
    x = torch.randn(5, h + 1, 4)
    a = torch.rand(5, h, 2) * 2 - 1
    z_heads, z_pred, z_tgt = wm._unroll(x, a)
    assert len(calls) == h
    assert z_heads.shape == z_pred.shape == z_tgt.shape == (5, h, 16)
    with pytest.raises(ValueError, match="T\\+1"):
        wm.loss(x[:, :h], a, torch.zeros(5, h), torch.zeros(5, h, dtype=torch.bool))


@pytest.mark.parametrize("variant", ["state", "latent"])
def test_losses_finite_and_decreasing_on_tiny_dataset(variant):
    torch.manual_seed(0)
    h = 1 if variant == "state" else 3
    x_dim, a_dim, n = 6, 2, 64
    # Tiny deterministic system: x' = 0.9 x + pad(a), reward = 1 when x_0 > 0.
    x0 = torch.randn(n, x_dim)
    acts = torch.rand(n, h, a_dim) * 2 - 1
    xs = [x0]
    for t in range(h):
        xs.append(0.9 * xs[-1] + torch.nn.functional.pad(acts[:, t], (0, x_dim - a_dim)))
    x = torch.stack(xs, 1)  # (n, h+1, x_dim)
    r = (x[:, :-1, 0] > 0).float()
    done = torch.zeros(n, h, dtype=torch.bool)
    if variant == "state":
        wm = StateWorldModel(x_dim, a_dim, hidden_dim=32, num_layers=2, **KW)
    else:
        wm = LatentWorldModel(x_dim, a_dim, hidden_dim=32, num_layers=2, latent_dim=16, **KW)
    opt = torch.optim.Adam(wm.parameters(), lr=3e-3)
    losses = []
    for _ in range(60):
        loss, info = wm.loss(x, acts, r, done)
        opt.zero_grad()
        loss.backward()
        opt.step()
        wm.update()
        losses.append(loss.item())
        assert all(torch.isfinite(torch.tensor(v)) for v in info.values())
    assert losses[-1] < 0.5 * losses[0]
    # planner-facing shapes
    z = wm.encode(torch.randn(2, 7, x_dim))
    a = torch.zeros(2, 7, a_dim)
    assert wm.next(z, a).shape == z.shape
    assert wm.reward(z, a).shape == (2, 7)
    assert wm.q(z, a).shape == (3, 2, 7)
    assert wm.pi(z).shape == (2, 7, a_dim)
