"""The flow_matching policy's EMA of its weights (``ema_decay``): exact averages with the warm-up, training
runs the trained weights and sampling the averaged ones, save/load, the trained weights untouched, errors."""

import pytest
import torch
from test_flow_matching import make_batch, make_config, make_policy
from test_layers import constant_linear
from torch import nn

from lerobot_flowmpc.policies.flow_matching.ema import WeightsEMA
from lerobot_flowmpc.policies.flow_matching.modeling_flow_matching import FlowMatchingPolicy


def test_ema_follows_the_warm_up_then_the_decay_exactly():
    net = constant_linear(0.0)
    ema = WeightsEMA({"net": net}, decay=0.2)
    expected = 0.0
    for decay, value in zip([0.1, 2 / 11, 0.2], [10.0, 20.0, 40.0], strict=True):  # (1+n)/(10+n), then 0.2
        nn.init.constant_(net.weight, value)
        assert ema.current_decay() == pytest.approx(decay)
        ema.update({"net": net})
        expected = decay * expected + (1 - decay) * value
        torch.testing.assert_close(ema["net"].weight, torch.full((1, 2), expected), rtol=1e-6, atol=0)
    assert expected == pytest.approx(0.2 * (2 / 11 * 9 + 9 / 11 * 20) + 0.8 * 40)  # 35.56..., by hand
    assert int(ema.num_updates) == 3 and not any(p.requires_grad for p in ema.parameters())


def test_ema_refuses_other_networks_and_decays_outside_0_1():
    ema = WeightsEMA({"net": constant_linear(0.0)}, decay=0.9)
    with pytest.raises(ValueError, match=r"EMA of \['net'\] updated from \['other'\]"):
        ema.update({"other": constant_linear(0.0)})
    for decay in (1.0, 0.0, -0.5):
        with pytest.raises(ValueError, match=rf"EMA decay must be in \(0, 1\), got {decay}"):
            WeightsEMA({"net": constant_linear(0.0)}, decay=decay)


def _train(policy: FlowMatchingPolicy, steps: int) -> None:
    torch.manual_seed(0)  # the random crops draw from the global generator
    opt = torch.optim.Adam(policy.get_optim_params(), lr=1e-2)
    for step in range(steps):
        loss, _ = policy(make_batch(True), generator=torch.Generator().manual_seed(step))
        loss.backward()
        opt.step()
        opt.zero_grad()
        policy.update()


def test_the_ema_leaves_the_trained_weights_and_the_optimizer_as_without_it():
    plain, averaged = make_policy(True), make_policy(True, ema_decay=0.9)
    assert len(averaged.get_optim_params()) == len(list(plain.parameters()))  # the copies are not optimized
    _train(plain, 3)
    _train(averaged, 3)
    ema_keys = {k for k in averaged.state_dict() if k.startswith("ema.")}
    assert set(averaged.state_dict()) - ema_keys == set(plain.state_dict())
    for name, value in plain.state_dict().items():
        torch.testing.assert_close(averaged.state_dict()[name], value, rtol=0, atol=0)
    assert int(averaged.ema.num_updates) == 3 and not any(k.startswith("ema.") for k in plain.state_dict())


def test_training_runs_the_trained_weights_and_sampling_the_averaged_ones():
    policy = make_policy(True, ema_decay=0.9)
    _train(policy, 3)
    trained, averaged = make_policy(True).eval(), make_policy(True).eval()  # plain FMs with either weight set
    trained.load_state_dict({k: v for k, v in policy.state_dict().items() if not k.startswith("ema.")})
    averaged.load_state_dict({k: v for k, v in policy.state_dict().items() if not k.startswith("ema.")})
    for name, module in policy.ema.copies.items():
        getattr(averaged, name).load_state_dict(module.state_dict())
    batch = make_batch(True)
    policy.eval()
    got = policy.sample_action_chunks(batch, 2, generator=torch.Generator().manual_seed(0))
    expected = averaged.sample_action_chunks(batch, 2, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(got, expected, rtol=0, atol=0)
    torch.testing.assert_close(policy.encode_observations(batch), averaged.encode_observations(batch),
                               rtol=0, atol=0)
    other = trained.sample_action_chunks(batch, 2, generator=torch.Generator().manual_seed(0))
    assert not torch.equal(got, other)  # three updates at decay 0.1-0.25 left the averages elsewhere
    policy.train()  # the loss is the trained weights' (the same random crops: the global seed)
    torch.manual_seed(2)
    loss, _ = policy(batch, generator=torch.Generator().manual_seed(1))
    trained.train()
    torch.manual_seed(2)
    torch.testing.assert_close(loss, trained(batch, generator=torch.Generator().manual_seed(1))[0],
                               rtol=0, atol=0)


def test_save_load_keeps_the_averages_and_the_update_count_exactly(tmp_path):
    policy, batch = make_policy(False, ema_decay=0.99), make_batch(False)
    opt = torch.optim.Adam(policy.get_optim_params(), lr=1e-2)
    for _ in range(2):
        policy(batch)[0].backward()
        opt.step()
        policy.update()
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = FlowMatchingPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.config.ema_decay == 0.99 and int(loaded.ema.num_updates) == 2
    given = FlowMatchingPolicy.from_pretrained(tmp_path / "ckpt", config=make_config(False, ema_decay=0.99))
    assert int(given.ema.num_updates) == 2  # a config given (lerobot-eval, FlowMPC) keeps the saved EMA
    for name, value in policy.state_dict().items():
        torch.testing.assert_close(given.state_dict()[name], value, rtol=0, atol=0)
    for name, value in policy.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[name], value, rtol=0, atol=0)
    policy.eval()
    torch.testing.assert_close(
        loaded.sample_action_chunks(batch, 2, generator=torch.Generator().manual_seed(0)),
        policy.sample_action_chunks(batch, 2, generator=torch.Generator().manual_seed(0)), rtol=0, atol=0)


def test_a_checkpoint_without_an_ema_loaded_with_one_starts_it_from_its_weights(tmp_path):
    plain, batch = make_policy(True), make_batch(True)
    _train(plain, 2)
    plain.save_pretrained(tmp_path / "ckpt")
    loaded = FlowMatchingPolicy.from_pretrained(tmp_path / "ckpt", config=make_config(True, ema_decay=0.9))
    assert int(loaded.ema.num_updates) == 0
    for name, module in loaded.ema.copies.items():  # the loaded weights, not the random ones of __init__
        for key, value in getattr(plain, name).state_dict().items():
            torch.testing.assert_close(module.state_dict()[key], value, rtol=0, atol=0)
    plain.eval()
    torch.testing.assert_close(
        loaded.sample_action_chunks(batch, 2, generator=torch.Generator().manual_seed(0)),
        plain.sample_action_chunks(batch, 2, generator=torch.Generator().manual_seed(0)), rtol=0, atol=0)


def test_ema_decay_outside_0_1_is_a_one_line_error():
    with pytest.raises(ValueError, match=r"ema_decay must be in \[0, 1\) \(0: no EMA; e.g. 0.999\), got 1.0"):
        make_config(True, ema_decay=1.0)
