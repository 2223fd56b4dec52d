"""Unit tests of the flow_matching policy: integration, loss masking, sampling API, save/load."""

import copy
import json

import pytest
import torch

from lerobot.configs import FeatureType, PolicyFeature

from lerobot_flowmpc.policies.flow_matching.configuration_flow_matching import FlowMatchingConfig
from lerobot_flowmpc.policies.flow_matching.modeling_flow_matching import FlowMatchingPolicy
from lerobot_flowmpc.policies.flow_matching.processor_flow_matching import (
    make_flow_matching_pre_post_processors,
)

# Tiny models: one thread avoids heavy oversubscription slowdowns on a shared 2-core machine.
torch.set_num_threads(1)

STATE, ACT, CAM = "observation.state", "action", "observation.images.base_camera"
B, D_S, D_A, H, IMG = 3, 5, 4, 8, 24


def make_config(with_camera: bool = True, **overrides) -> FlowMatchingConfig:
    inputs = {STATE: PolicyFeature(FeatureType.STATE, (D_S,))}
    if with_camera:
        inputs[CAM] = PolicyFeature(FeatureType.VISUAL, (3, IMG, IMG))
    kwargs = dict(
        device="cpu",
        input_features=inputs,
        output_features={ACT: PolicyFeature(FeatureType.ACTION, (D_A,))},
        horizon=H,
        n_action_steps=4,
        down_dims=(16, 32),
        time_embed_dim=16,
        vision_backbone="small_conv",
        small_conv_channels=(8, 8),
        spatial_softmax_num_keypoints=4,
        crop_shape=(20, 20),
    )
    kwargs.update(overrides)
    return FlowMatchingConfig(**kwargs)


def make_policy(with_camera: bool = True, seed: int = 0, **overrides) -> FlowMatchingPolicy:
    torch.manual_seed(seed)
    return FlowMatchingPolicy(make_config(with_camera, **overrides))


def make_batch(with_camera: bool = True, steps: int = 2, seed: int = 1) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    batch = {
        STATE: torch.randn(B, steps, D_S, generator=g),
        ACT: torch.rand(B, H, D_A, generator=g) * 2 - 1,
        "action_is_pad": torch.zeros(B, H, dtype=torch.bool),
    }
    if with_camera:
        batch[CAM] = torch.randn(B, steps, 3, IMG, IMG, generator=g)
    return batch


def snapshot(batch: dict) -> dict:
    return {k: v.clone() if isinstance(v, torch.Tensor) else copy.deepcopy(v) for k, v in batch.items()}


def assert_same_batch(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


# ---------------------------------------------------------------- Euler integration
def test_euler_constant_velocity_lands_exactly():
    policy = make_policy(with_camera=False, num_inference_steps=4, clip_sample_range=None).eval()
    c = torch.tensor([1.5, -0.25, 0.75, 2.0])
    times = []

    def const_field(x_t, t, cond):
        times.append(t.clone())
        return c.expand_as(x_t)

    policy.velocity = const_field
    noise = torch.arange(B * H * D_A, dtype=torch.float32).reshape(B, H, D_A) / 4  # dyadic values
    out = policy.sample_action_chunks(make_batch(False), num_samples=1, noise=noise)
    # x_0 = x_1 + sum_k dt * c = x_1 - c (dt = -1/4 is exact in float32)
    torch.testing.assert_close(out[:, 0], noise - c, rtol=0, atol=0)
    assert [float(t[0]) for t in times] == [1.0, 0.75, 0.5, 0.25]
    assert all(t.shape == (B,) for t in times)


def test_euler_time_linear_velocity_matches_riemann_sum():
    policy = make_policy(with_camera=False, num_inference_steps=4, clip_sample_range=None).eval()
    c = torch.tensor([1.0, 2.0, -4.0, 0.5])
    policy.velocity = lambda x_t, t, cond: c * t[:, None, None].expand_as(x_t)
    noise = torch.zeros(B, H, D_A)
    out = policy.sample_action_chunks(make_batch(False), num_samples=1, noise=noise)
    # Euler with v = c t: x_0 = x_1 - (1/N) sum_{k<N} c (1 - k/N) = -c (N + 1) / (2N) = -5/8 c for N = 4.
    torch.testing.assert_close(out[:, 0], (-5 / 8 * c).expand(B, H, D_A), rtol=0, atol=0)


def test_euler_on_point_mass_flow_reaches_target():
    """v(x, t) = (x - a) / t is the exact FM field of the data point a; Euler follows the straight line."""
    policy = make_policy(with_camera=False, num_inference_steps=10, clip_sample_range=None).eval()
    target = torch.rand(B, H, D_A) * 2 - 1
    policy.velocity = lambda x_t, t, cond: (x_t - target.repeat_interleave(1, 0)) / t[:, None, None]
    noise = torch.randn(B, H, D_A, generator=torch.Generator().manual_seed(3))
    out = policy.sample_action_chunks(make_batch(False), num_samples=1, noise=noise)
    torch.testing.assert_close(out[:, 0], target, rtol=0, atol=1e-6)


# ---------------------------------------------------------------- loss
@pytest.mark.parametrize("with_camera", [False, True])
def test_loss_ignores_padded_actions(with_camera):
    policy = make_policy(with_camera)
    batch = make_batch(with_camera)
    batch["action_is_pad"][:, 5:] = True

    def loss_of(b):
        torch.manual_seed(3)  # the random crop draws from the global RNG
        return policy(b, generator=torch.Generator().manual_seed(7))[0]

    loss_a = loss_of(batch)
    changed = dict(batch)
    changed[ACT] = batch[ACT].clone()
    changed[ACT][:, 5:] = 100.0
    loss_b = loss_of(changed)
    assert torch.equal(loss_a, loss_b)
    # Changing a valid step does change the loss, so the mask is not hiding everything.
    changed[ACT][:, 0] += 1.0
    loss_c = loss_of(changed)
    assert not torch.allclose(loss_a, loss_c)


def test_loss_matches_manual_flow_matching_objective():
    policy = make_policy(with_camera=False)
    batch = make_batch(False)
    batch["action_is_pad"][0, 6:] = True
    g = torch.Generator().manual_seed(11)
    noise = torch.randn(batch[ACT].shape, generator=g)
    t = torch.rand(B, generator=g)
    act = batch[ACT].clone()
    act[0, 6:] = act[0, 5]  # padded steps are copies of the last valid one
    x_t = t[:, None, None] * noise + (1 - t[:, None, None]) * act
    pred = policy.velocity(x_t, t, policy._global_cond(batch))
    err = (pred - (noise - act)) ** 2
    mask = (~batch["action_is_pad"])[..., None].float()
    expected = (err * mask).sum() / (mask.sum() * D_A)
    loss, info = policy(batch, generator=torch.Generator().manual_seed(11))
    torch.testing.assert_close(loss, expected, rtol=1e-6, atol=1e-7)
    per_sample, _ = policy(batch, reduction="none", generator=torch.Generator().manual_seed(11))
    assert per_sample.shape == (B,)
    expected_ps = (err * mask).sum((1, 2)) / (mask.sum((1, 2)) * D_A)
    torch.testing.assert_close(per_sample, expected_ps, rtol=1e-6, atol=1e-7)
    assert info["fm_loss"] == pytest.approx(loss.item())


def test_beta_time_sampling_trains():
    policy = make_policy(with_camera=False, time_sampling="beta")
    torch.manual_seed(0)
    t = policy._sample_time(4000, torch.device("cpu"), None)
    assert float(t.min()) >= 0.001 and float(t.max()) <= 1.0
    # Beta(1.5, 1) has mean 0.6, mapped by 0.999 * x + 0.001.
    assert float(t.mean()) == pytest.approx(0.6 * 0.999 + 0.001, abs=0.02)
    loss, _ = policy(make_batch(False))
    loss.backward()
    assert torch.isfinite(loss)


# ---------------------------------------------------------------- no mutation
@pytest.mark.parametrize("with_camera", [False, True])
def test_forward_and_select_action_do_not_mutate_batch(with_camera):
    policy = make_policy(with_camera)
    batch = make_batch(with_camera)
    before = snapshot(batch)
    policy(batch)
    assert_same_batch(batch, before)
    policy.eval()
    obs = {STATE: batch[STATE][:, -1], ACT: batch[ACT][:, 0]}
    if with_camera:
        obs[CAM] = batch[CAM][:, -1]
    before = snapshot(obs)
    policy.select_action(obs)
    policy.predict_action_chunk(obs)
    policy.sample_action_chunks(batch, num_samples=2)
    assert_same_batch(obs, before)


# ---------------------------------------------------------------- sampling API
@pytest.mark.parametrize("with_camera", [False, True])
def test_sample_action_chunks_shape_reproducible_diverse(with_camera):
    policy = make_policy(with_camera).eval()
    batch = make_batch(with_camera)
    a = policy.sample_action_chunks(batch, 24, generator=torch.Generator().manual_seed(5))
    b = policy.sample_action_chunks(batch, 24, generator=torch.Generator().manual_seed(5))
    c = policy.sample_action_chunks(batch, 24, generator=torch.Generator().manual_seed(6))
    assert a.shape == (B, 24, H, D_A)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    # Samples of one observation differ from each other (std over the sample axis is clearly > 0).
    assert float(a.std(dim=1).mean()) > 0.05
    assert float(a.abs().max()) <= 1.0  # clipped to the normalized action range


def test_sample_reuses_one_encoding_and_one_unet_call_per_step():
    policy = make_policy(True, num_inference_steps=5).eval()
    calls = {"unet": 0, "enc": 0, "unet_batch": set()}

    def count_unet(_m, args):
        calls["unet"] += 1
        calls["unet_batch"].add(args[0].shape[0])

    def count_enc(_m, args):
        calls["enc"] += 1

    policy.unet.register_forward_pre_hook(count_unet)
    policy.rgb_encoder[0].register_forward_pre_hook(count_enc)
    batch = make_batch(True)
    policy.sample_action_chunks(batch, 24, generator=torch.Generator().manual_seed(0))
    assert calls == {"unet": 5, "enc": 1, "unet_batch": {B * 24}}
    # A precomputed z_viz skips the encoder and gives the same samples.
    z = policy.encode_observations(batch)
    assert z.shape == (B, 2, policy.viz_dim)
    calls["enc"] = 0
    with_z = policy.sample_action_chunks(batch, 24, generator=torch.Generator().manual_seed(0), z_viz=z)
    without = policy.sample_action_chunks(batch, 24, generator=torch.Generator().manual_seed(0))
    assert calls["enc"] == 1  # only the call without z_viz
    assert torch.equal(with_z, without)


def test_batched_sampling_equals_per_observation_loop():
    policy = make_policy(True).eval()
    batch = make_batch(True)
    noise = torch.randn(B * 3, H, D_A, generator=torch.Generator().manual_seed(2))
    batched = policy.sample_action_chunks(batch, 3, noise=noise)
    for i in range(B):
        one = {STATE: batch[STATE][i : i + 1], CAM: batch[CAM][i : i + 1]}
        single = policy.sample_action_chunks(one, 3, noise=noise[3 * i : 3 * i + 3])
        torch.testing.assert_close(batched[i : i + 1], single, rtol=0, atol=1e-5)


def test_single_frame_is_repeated_like_episode_start():
    policy = make_policy(True).eval()
    batch = make_batch(True, steps=1)
    twice = {STATE: batch[STATE].repeat(1, 2, 1), CAM: batch[CAM].repeat(1, 2, 1, 1, 1)}
    noise = torch.randn(B * 2, H, D_A, generator=torch.Generator().manual_seed(4))
    torch.testing.assert_close(
        policy.sample_action_chunks(batch, 2, noise=noise),
        policy.sample_action_chunks(twice, 2, noise=noise),
        rtol=0, atol=0,
    )
    assert make_policy(False).encode_observations(batch).shape == (B, 1, 0)
    assert make_policy(False).viz_dim == 0


def test_select_action_executes_one_chunk_then_replans():
    policy = make_policy(True).eval()
    calls = []
    policy.unet.register_forward_pre_hook(lambda m, a: calls.append(1))
    batch = make_batch(True, steps=1)
    obs = {STATE: batch[STATE][:, 0], CAM: batch[CAM][:, 0]}
    noise = torch.randn(B, H, D_A, generator=torch.Generator().manual_seed(9))
    chunk = policy.predict_action_chunk({STATE: batch[STATE], CAM: batch[CAM]}, noise=noise)
    assert chunk.shape == (B, 4, D_A)
    n_steps = policy.config.num_inference_steps
    calls.clear()
    policy.reset()
    actions = [policy.select_action(obs, noise=noise) for _ in range(4)]
    assert len(calls) == n_steps  # one chunk for the first 4 calls
    torch.testing.assert_close(torch.stack(actions, 1), chunk, rtol=0, atol=0)
    policy.select_action(obs)
    assert len(calls) == 2 * n_steps


def test_missing_camera_at_inference_is_a_clear_error():
    policy = make_policy(True).eval()
    with pytest.raises(ValueError, match="lacks camera"):
        policy.select_action({STATE: torch.zeros(1, D_S)})


# ---------------------------------------------------------------- save / load
@pytest.mark.parametrize(("with_camera", "pool", "out_relu"),
                         [(False, "spatial_softmax", True), (True, "spatial_softmax", True),
                          (True, "flatten", True), (True, "flatten", False)])
def test_save_load_round_trip_is_exact(tmp_path, with_camera, pool, out_relu):
    policy = make_policy(with_camera, small_conv_pool=pool, small_conv_out_relu=out_relu)
    batch = make_batch(with_camera)
    # One optimizer step so that weights differ from a fresh init with the same seed.
    opt = torch.optim.Adam(policy.parameters(), lr=1e-2)
    policy(batch)[0].backward()
    opt.step()
    policy.eval()
    expected = policy.sample_action_chunks(batch, 4, generator=torch.Generator().manual_seed(0))
    expected_loss = policy(batch, generator=torch.Generator().manual_seed(1))[0]
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = FlowMatchingPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.config.type == "flow_matching" and not loaded.training
    assert loaded.config.small_conv_out_relu is out_relu
    got = loaded.sample_action_chunks(batch, 4, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(got, expected, rtol=0, atol=0)
    torch.testing.assert_close(loaded(batch, generator=torch.Generator().manual_seed(1))[0], expected_loss,
                               rtol=0, atol=0)


def test_flatten_pool_keeps_the_latent_width_and_sees_where_a_pixel_is():
    policy = make_policy(True, small_conv_pool="flatten").eval()
    batch = make_batch(True)
    z = policy.encode_observations(batch)
    assert z.shape == (B, 2, 2 * 4) and policy.viz_dim == 8
    enc = policy.rgb_encoder[0]
    assert enc.out.in_features == 8 * 5 * 5  # 20x20 crop -> two stride-2 convs -> (8, 5, 5), flattened
    # the same bright blob at two places of a blank image: different latents before the output ReLU
    a, b = torch.zeros(1, 3, 20, 20), torch.zeros(1, 3, 20, 20)
    a[..., 2:6, 2:6], b[..., 12:16, 12:16] = 3.0, 3.0
    feats = [enc.out(enc.pool(enc.backbone(x))) for x in (a, b)]
    assert not torch.allclose(feats[0], feats[1])


@pytest.mark.parametrize("out_relu", [True, False])
def test_small_conv_out_relu_is_the_only_difference_on_the_latent(out_relu):
    policy = make_policy(True, small_conv_pool="flatten", small_conv_out_relu=out_relu).eval()
    enc = policy.rgb_encoder[0]
    x = torch.randn(6, 3, 20, 20, generator=torch.Generator().manual_seed(0))
    linear = enc.out(enc.pool(enc.backbone(x)))  # (6, 8) before the optional ReLU
    assert (linear < 0).any() and (linear > 0).any()
    torch.testing.assert_close(enc(x), linear.relu() if out_relu else linear, rtol=0, atol=0)


def test_resnet_encoder_builds_offline_and_encodes():
    policy = make_policy(True, vision_backbone="resnet18", crop_shape=None).eval()
    z = policy.encode_observations(make_batch(True))
    assert z.shape == (B, 2, 2 * 4) and policy.viz_dim == 8
    assert torch.isfinite(z).all()


# ---------------------------------------------------------------- config / features
def test_delta_indices_follow_brief():
    cfg = make_config(n_obs_steps=3, horizon=16)
    assert cfg.observation_delta_indices == [-2, -1, 0]
    assert cfg.action_delta_indices == list(range(16))
    assert cfg.reward_delta_indices is None
    assert cfg.get_optimizer_preset().lr == cfg.optimizer_lr
    assert cfg.get_scheduler_preset().num_warmup_steps == cfg.scheduler_warmup_steps


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"horizon": 6, "down_dims": (16, 32, 64)}, "divisible"),
        ({"n_action_steps": 9}, "n_action_steps"),
        ({"time_sampling": "logit_normal"}, "time_sampling"),
        ({"num_inference_steps": 0}, "num_inference_steps"),
        ({"vision_backbone": "vit"}, "vision_backbone"),
        ({"crop_shape": (0, 4)}, "crop_shape"),
        ({"small_conv_pool": "avg"}, "small_conv_pool"),
    ],
)
def test_bad_config_values_raise(overrides, message):
    with pytest.raises(ValueError, match=message):
        make_config(**overrides)


def test_validate_features_errors_name_the_problem():
    cfg = make_config(True)
    cfg.output_features = {}
    with pytest.raises(ValueError, match="'action' feature"):
        FlowMatchingPolicy(cfg)
    cfg = make_config(True)
    cfg.input_features = {CAM: cfg.input_features[CAM]}
    with pytest.raises(ValueError, match="observation.state"):
        FlowMatchingPolicy(cfg)
    with pytest.raises(ValueError, match="Camera mismatch"):
        FlowMatchingPolicy(make_config(True, camera_names=["hand_camera"]))
    with pytest.raises(ValueError, match="crop_shape"):
        FlowMatchingPolicy(make_config(True, crop_shape=(30, 30)))
    assert FlowMatchingPolicy(make_config(True, camera_names=["base_camera"])).image_keys == [CAM]  # accepted


def test_processor_step_names_match_lerobot_defaults(tmp_path):
    pre, post = make_flow_matching_pre_post_processors(make_config(True), dataset_stats=None)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    pre_json = json.loads((tmp_path / "policy_preprocessor.json").read_text())
    post_json = json.loads((tmp_path / "policy_postprocessor.json").read_text())
    assert [s["registry_name"] for s in pre_json["steps"]] == [
        "rename_observations_processor", "to_batch_processor", "device_processor", "normalizer_processor"
    ]
    assert [s["registry_name"] for s in post_json["steps"]] == ["unnormalizer_processor", "device_processor"]
