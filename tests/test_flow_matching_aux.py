"""The flow_matching policy's auxiliary loss (``aux_env_state_coef``): z_viz regresses the privileged
environment state during training only. Exact loss, the state leaves the inputs, save/load, errors."""

import pytest
import torch
from test_flow_matching import CAM, STATE, make_batch, make_config, snapshot

from lerobot.configs import FeatureType, PolicyFeature

from lerobot_flowmpc.policies.flow_matching.modeling_flow_matching import FlowMatchingPolicy

ENV, D_E = "observation.environment_state", 6
STATS = {ENV: {"min": torch.full((D_E,), -2.0), "max": torch.linspace(1.0, 3.0, D_E)}}


def aux_policy(coef: float = 0.5, seed: int = 0, **overrides) -> FlowMatchingPolicy:
    cfg = make_config(True, aux_env_state_coef=coef, **overrides)
    cfg.input_features[ENV] = PolicyFeature(FeatureType.ENV, (D_E,))  # as lerobot-train sets it
    torch.manual_seed(seed)
    return FlowMatchingPolicy(cfg, dataset_stats=STATS)


def aux_batch() -> dict[str, torch.Tensor]:
    batch = make_batch(True)
    batch[ENV] = torch.randn(batch[STATE].shape[0], 2, D_E, generator=torch.Generator().manual_seed(5))
    return batch


def test_aux_loss_is_the_fm_loss_plus_the_heads_error_on_the_normalized_state():
    policy, batch = aux_policy(coef=0.5).eval(), aux_batch()  # eval: a centre crop, no random one
    before = snapshot(batch)
    loss, info = policy(batch, generator=torch.Generator().manual_seed(3))
    assert set(before) == set(batch) and all(torch.equal(before[k], batch[k]) for k in batch)  # not mutated
    fm_only = FlowMatchingPolicy(make_config(True)).eval()  # no head: its FM loss on the same draws
    fm_only.load_state_dict({k: v for k, v in policy.state_dict().items() if not k.startswith("aux_")})
    fm_loss, _ = fm_only(batch, generator=torch.Generator().manual_seed(3))
    z = policy.encode_observations(batch)  # (B, 2, viz_dim)
    lo, hi = STATS[ENV]["min"], STATS[ENV]["max"]
    target = 2 * (batch[ENV] - lo) / (hi - lo) - 1  # (B, 2, D_E) in [-1, 1] where inside [min, max]
    aux = (z @ policy.aux_head.weight.T + policy.aux_head.bias - target).pow(2).mean()
    torch.testing.assert_close(loss, fm_loss + 0.5 * aux, rtol=1e-6, atol=1e-7)
    assert info["fm_loss"] == pytest.approx(fm_loss.item()) and info["aux_loss"] == pytest.approx(aux.item())
    per_sample, _ = policy(batch, reduction="none", generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(per_sample.mean(), loss, rtol=1e-6, atol=1e-7)


def test_the_state_is_a_target_only_and_sampling_is_the_plain_fms():
    policy = aux_policy().eval()
    assert ENV not in policy.config.input_features and policy.config.aux_env_state_dim == D_E
    assert set(policy.config.input_features) == {STATE, CAM}  # deployment needs no privileged state
    torch.testing.assert_close(policy.aux_min, STATS[ENV]["min"], rtol=0, atol=0)
    torch.manual_seed(0)
    plain = FlowMatchingPolicy(make_config(True)).eval()  # same seed: the head is made last, all else equal
    batch = make_batch(True)  # no environment state at inference
    got = policy.sample_action_chunks(batch, 3, generator=torch.Generator().manual_seed(0))
    expected = plain.sample_action_chunks(batch, 3, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(got, expected, rtol=0, atol=0)


def test_save_load_keeps_the_head_and_its_normalization_exactly(tmp_path):
    policy, batch = aux_policy(), aux_batch()
    opt = torch.optim.Adam(policy.parameters(), lr=1e-2)
    policy(batch)[0].backward()
    opt.step()
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = FlowMatchingPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.config.aux_env_state_dim == D_E and ENV not in loaded.config.input_features
    for name, value in policy.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[name], value, rtol=0, atol=0)
    policy.train(False)
    torch.testing.assert_close(loaded(batch, generator=torch.Generator().manual_seed(1))[0],
                               policy(batch, generator=torch.Generator().manual_seed(1))[0], rtol=0, atol=0)


def test_aux_errors_name_the_fix():
    with pytest.raises(ValueError, match=r"collected with --env.privileged_state=true, or set "
                                         r"--policy.aux_env_state_coef=0"):
        FlowMatchingPolicy(make_config(True, aux_env_state_coef=0.5))  # no environment state in the data
    with pytest.raises(ValueError, match="drop --policy.aux_env_state_coef or --policy.use_env_state"):
        make_config(True, aux_env_state_coef=0.5, use_env_state=True)
    with pytest.raises(ValueError, match="must be >= 0"):
        make_config(True, aux_env_state_coef=-1.0)
    with pytest.raises(ValueError, match="the training batch lacks 'observation.environment_state'"):
        aux_policy()(make_batch(True))
