"""The cached FM latent (``python -m lerobot_flowmpc.datasets.latents``): equal to the frozen encoder's
output, the same model states and world-model loss as from images, and refused when another FM encoder made
it."""

import json
import shutil
from functools import partial

import pytest
import torch
from test_flowmpc_policy import small_cfg

from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from lerobot_flowmpc.datasets.latents import cache_fm_latents, load_frozen_fm, main
from lerobot_flowmpc.policies.flowmpc.latent_cache import (
    FM_LATENT,
    LATENT_META_FILE,
    encode_frames,
    encoder_hash,
)
from lerobot_flowmpc.policies.flowmpc.modeling_flowmpc import FlowMPCPolicy
from lerobot_flowmpc.policies.flowmpc.processor_flowmpc import make_flowmpc_pre_post_processors

CAM = f"{OBS_IMAGES}.base_camera"
D_S, WRITE_BATCH = 7, 8
# Encoding the same frame inside batches of other sizes changes the float summation order of the conv /
# linear kernels (observed differences ~1e-8), so latents compared across batchings agree to 1e-6.
ATOL = 1e-6


@pytest.fixture(scope="module")
def cached(tiny_dataset, fm_checkpoint, tmp_path_factory):
    """(source dataset, FM checkpoint, cached dataset without images, cached dataset with images)."""
    src = tiny_dataset(state_dim=D_S, with_camera=True, n_episodes=3)
    fm_dir = fm_checkpoint(dataset=src)
    out = tmp_path_factory.mktemp("latent")
    no_img = cache_fm_latents(src, str(fm_dir), out / "no_img", drop_images=True, batch_size=WRITE_BATCH)
    with_img = cache_fm_latents(src, str(fm_dir), out / "with_img", batch_size=WRITE_BATCH)
    return src, fm_dir, no_img, with_img


def latents(dataset) -> torch.Tensor:
    """The stored observation.fm_latent of every frame (N, viz_dim)."""
    return torch.stack([torch.as_tensor(dataset.hf_dataset[i][FM_LATENT]) for i in range(len(dataset))])


def training_batch(dataset, cfg, rows, pre) -> dict[str, torch.Tensor]:
    """Rows ``rows`` of ``dataset`` sliced as lerobot-train slices them for ``cfg``, preprocessed."""
    ds = LeRobotDataset(dataset.repo_id, root=dataset.root,
                        delta_timestamps=resolve_delta_timestamps(cfg, dataset.meta))
    batch = torch.utils.data.default_collate([ds[i] for i in rows])
    return pre(batch)


def test_cached_latent_is_the_frozen_encoders_output(cached):
    src, fm_dir, no_img, with_img = cached
    assert FM_LATENT in no_img.meta.features and CAM not in no_img.meta.features
    assert CAM in with_img.meta.features and no_img.meta.total_frames == src.meta.total_frames
    fm, pre = load_frozen_fm(str(fm_dir))
    meta = json.loads((no_img.root / LATENT_META_FILE).read_text())
    assert meta["encoder_hash"] == encoder_hash(fm) and meta["viz_dim"] == fm.viz_dim == 8
    assert meta["fm_policy_path"] == str(fm_dir) and meta["images_dropped"] is True
    cache = latents(no_img)
    # The first write batch, encoded again in the same batch: bit-for-bit the stored latent.
    first = torch.utils.data.default_collate([src[i] for i in range(WRITE_BATCH)])
    assert torch.equal(encode_frames(fm, pre, first), cache[:WRITE_BATCH])
    # Every frame one at a time (other batch sizes: see ATOL).
    each = torch.cat([encode_frames(fm, pre, torch.utils.data.default_collate([src[i]]))
                      for i in range(len(src))])
    torch.testing.assert_close(each, cache, atol=ATOL, rtol=0)
    assert torch.equal(cache, latents(with_img))
    stats = no_img.meta.stats[FM_LATENT]
    torch.testing.assert_close(torch.as_tensor(stats["mean"]), cache.mean(0).double(), atol=1e-6, rtol=0)


@pytest.mark.parametrize("variant,horizon", [("state", 1), ("latent", 3)])
def test_model_states_and_loss_from_the_cache_equal_those_from_images(cached, variant, horizon):
    src, fm_dir, no_img, with_img = cached
    torch.manual_seed(0)
    policy = FlowMPCPolicy(small_cfg(fm_dir, world_model=variant, horizon=horizon), dataset_meta=no_img.meta)
    pre, _ = make_flowmpc_pre_post_processors(policy.config)
    rows = [0, 4, 9, 13, 17, 25]  # across episode ends: padded frames at 9 and 25 with horizon 3
    from_images = training_batch(src, policy.config, rows, pre)
    from_cache = training_batch(no_img, policy.config, rows, pre)
    assert CAM not in from_cache and FM_LATENT not in from_images  # training read no video
    t = policy.config.train_horizon
    assert from_cache[FM_LATENT].shape == (len(rows), t + 1, policy.viz_dim)  # (B, T+1, viz_dim)
    assert torch.equal(from_cache[f"{FM_LATENT}_is_pad"], from_images[f"{OBS_STATE}_is_pad"])
    frames = {k: from_images[k] for k in (OBS_STATE, CAM)}
    torch.testing.assert_close(from_cache[FM_LATENT], policy.encode_viz(frames), atol=ATOL, rtol=0)
    x_img, x_cache = policy.model_states(from_images), policy.model_states(from_cache)
    assert x_cache.shape == (len(rows), t + 1, D_S + policy.viz_dim)
    torch.testing.assert_close(x_cache, x_img, atol=ATOL, rtol=0)
    policy.train()
    loss_img, info_img = policy.forward(from_images)
    loss_cache, info_cache = policy.forward(from_cache)
    torch.testing.assert_close(loss_cache, loss_img, atol=1e-5, rtol=1e-5)
    assert info_cache.keys() == info_img.keys()
    # A batch holding both uses the cache: the images are not encoded again.
    policy.encode_viz = lambda frames: pytest.fail("a batch with the cached latent must not be encoded")
    both = training_batch(with_img, policy.config, rows, pre)
    assert CAM in both
    torch.testing.assert_close(policy.model_states(both), x_img, atol=ATOL, rtol=0)
    assert ACTION in both


def test_a_cache_from_another_fm_encoder_is_refused(cached, fm_checkpoint, tmp_path):
    src, fm_dir, no_img, _ = cached
    other = fm_checkpoint(dataset=src, seed=1)  # same architecture, other weights
    with pytest.raises(ValueError, match=r"comes from FM encoder \w+ .*, but the policy's FM encoder is \w+"):
        FlowMPCPolicy(small_cfg(other), dataset_meta=no_img.meta)
    # A saved FlowMPC checkpoint is checked once its FM weights are loaded.
    ckpt = tmp_path / "flowmpc"
    FlowMPCPolicy(small_cfg(other)).save_pretrained(ckpt)
    with pytest.raises(ValueError, match="datasets.latents --fm_policy_path"):
        FlowMPCPolicy.from_pretrained(ckpt, dataset_meta=no_img.meta)
    ok = tmp_path / "flowmpc_ok"
    FlowMPCPolicy(small_cfg(fm_dir)).save_pretrained(ok)
    loaded = FlowMPCPolicy.from_pretrained(ok, dataset_meta=no_img.meta)
    assert encoder_hash(loaded.fm) == json.loads((no_img.root / LATENT_META_FILE).read_text())["encoder_hash"]
    # No sidecar: which encoder made the latent is unknown.
    copy = tmp_path / "no_sidecar"
    shutil.copytree(no_img.root, copy)
    (copy / LATENT_META_FILE).unlink()
    with pytest.raises(ValueError, match=f"no {LATENT_META_FILE}"):
        FlowMPCPolicy(small_cfg(fm_dir), dataset_meta=LeRobotDataset("x", root=copy).meta)


def test_writer_cli(cached, tmp_path, capsys):
    src, fm_dir, no_img, _ = cached
    out = tmp_path / "cli"
    assert main([f"--dataset.root={src.root}", f"--fm_policy_path={fm_dir}", f"--output_root={out}",
                 "--drop_images=true", "--batch_size=5"]) == 0
    assert f"wrote {src.meta.total_frames} frames with {FM_LATENT} (8,)" in capsys.readouterr().out
    written = LeRobotDataset("x", root=out)
    torch.testing.assert_close(latents(written), latents(no_img), atol=ATOL, rtol=0)
    for argv, msg in [
        ([f"--output_root={tmp_path / 'x'}", f"--dataset.root={src.root}"], "--fm_policy_path is required"),
        ([f"--fm_policy_path={fm_dir}", f"--output_root={out}", f"--dataset.root={src.root}"], "exists"),
        ([f"--fm_policy_path={fm_dir}", f"--output_root={tmp_path / 'y'}", f"--dataset.root={no_img.root}"],
         "already has"),
        ([f"--fm_policy_path={fm_dir}", f"--output_root={tmp_path / 'z'}", f"--dataset.root={tmp_path}"],
         "no meta/info.json"),
    ]:
        with pytest.raises(SystemExit, match=msg):
            main(argv)


def test_online_replay_holds_the_latent_not_the_images(cached, tmp_path):
    from types import SimpleNamespace

    from lerobot_flowmpc.online.checkpoint import write_rollouts_dataset
    from lerobot_flowmpc.online.collect import episodes_from_collection, replay_keys
    from lerobot_flowmpc.online.replay import replay_from_dataset

    src, fm_dir, no_img, _ = cached
    policy = FlowMPCPolicy(small_cfg(fm_dir), dataset_meta=no_img.meta)
    pre, _ = make_flowmpc_pre_post_processors(policy.config)
    encode = partial(encode_frames, policy.fm, pre)
    keys = replay_keys(policy.config, no_img.meta.features, latent=True)
    assert keys == [OBS_STATE, FM_LATENT, ACTION, "next.reward", "next.done", "next.success"]
    # Expert data: the cached column as stored, or the images encoded once (the same latent, see ATOL).
    from_cache = replay_from_dataset(no_img, keys)
    from_images = replay_from_dataset(src, keys, [CAM], encode)
    assert from_cache.keys == from_images.keys == keys
    assert torch.equal(torch.from_numpy(from_cache.column(FM_LATENT)), latents(no_img))
    torch.testing.assert_close(torch.from_numpy(from_images.column(FM_LATENT)), latents(no_img),
                               atol=ATOL, rtol=0)
    batch = from_cache.sample(4, torch.Generator().manual_seed(0), [0, 1], [0], [0])
    assert batch[FM_LATENT].shape == (4, 2, policy.viz_dim) and CAM not in batch  # (B, T+1, viz_dim)
    policy.forward(pre(batch))
    # Collected frames: encoded once from the frames as the replay would store them (uint8).
    g = torch.Generator().manual_seed(0)
    steps = 5
    data = {
        "observation": {OBS_STATE: torch.rand(2, steps + 1, D_S, generator=g),
                        CAM: torch.rand(2, steps + 1, 3, 32, 32, generator=g)},  # (B, T+1, C, H, W)
        ACTION: torch.rand(2, steps, 4, generator=g), "reward": torch.zeros(2, steps),
        "done": torch.tensor([[False] * 4 + [True], [False] * 5]),
        "success": torch.zeros(2, steps, dtype=torch.bool),
    }
    eps = episodes_from_collection(data, keys, [CAM], encode)
    assert [len(ep[ACTION]) for ep in eps] == [5, 5] and all(CAM not in ep for ep in eps)
    stored = (data["observation"][CAM][0, :5] * 255).round() / 255  # the uint8 frames the replay used to keep
    want = encode({OBS_STATE: data["observation"][OBS_STATE][0, :5], CAM: stored})
    torch.testing.assert_close(torch.from_numpy(eps[0][FM_LATENT]), want, atol=ATOL, rtol=0)
    # The online episodes written as a LeRobotDataset: a cached dataset FlowMPC accepts.
    for ep in eps:
        from_images.add_episode(ep)
    cfg = SimpleNamespace(output_dir=tmp_path, dataset=SimpleNamespace(repo_id="local/x"),
                          env=SimpleNamespace(task="PickCube-v1", task_description="pick"))
    meta = json.loads((no_img.root / LATENT_META_FILE).read_text())
    out = write_rollouts_dataset(cfg, from_images, src.meta, meta)
    rollouts = LeRobotDataset("local/x_online", root=out)
    assert rollouts.num_frames == 10 and CAM not in rollouts.meta.features
    FlowMPCPolicy(small_cfg(fm_dir), dataset_meta=rollouts.meta)
