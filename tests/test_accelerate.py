"""Multi-process training: ``accelerate launch`` of ``lerobot-train`` (LeRobot's multi-GPU path) with two
CPU processes (DDP over gloo) for the flow_matching policy, then for FlowMPC on the FM checkpoint it wrote."""

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_flowmpc.policies.flow_matching.modeling_flow_matching import FlowMatchingPolicy
from lerobot_flowmpc.policies.flowmpc.modeling_flowmpc import FlowMPCPolicy

REPO_ROOT = Path(__file__).resolve().parents[1]
STATE_DIM, STEPS = 6, 4
FM_ARGS = [
    "--policy.type=flow_matching",
    "--policy.ema_decay=0.9",  # the EMA copies must agree across ranks too (the per-rank digests)
    "--policy.horizon=4",
    "--policy.n_action_steps=2",
    "--policy.down_dims=[16,32]",
    "--policy.time_embed_dim=16",
    "--policy.vision_backbone=small_conv",
    "--policy.small_conv_channels=[8,8]",
    "--policy.spatial_softmax_num_keypoints=4",
    "--policy.crop_shape=[28,28]",
    "--policy.num_inference_steps=2",
]
FLOWMPC_ARGS = [
    "--policy.type=flowmpc",
    "--policy.world_model=latent",
    "--policy.horizon=2",
    "--policy.hidden_dim=32",
    "--policy.num_layers=1",
    "--policy.latent_dim=16",
    "--policy.num_q=2",
    "--policy.num_samples=16",
    "--policy.num_fm_samples=4",
    "--policy.num_elites=4",
    "--policy.iterations=1",
]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def accelerate_train(
    tmp_path: Path, data: LeRobotDataset, out: Path, *policy_args: str, script: list[str] | None = None,
    extra_env: dict[str, str] | None = None,
) -> str:
    """``accelerate launch --multi_gpu --num_processes=2 -m lerobot.scripts.lerobot_train ...`` on the CPU.

    Without GPUs, accelerate's multi-GPU launcher (torchrun) still starts two processes;
    ``--policy.device=cpu`` makes LeRobot's Accelerator run them as a MULTI_CPU (gloo) DDP job.
    """
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", HF_HUB_OFFLINE="1")
    env.update(extra_env or {}, WANDB_MODE="disabled")
    env["HF_HOME"] = str(tmp_path / "hf_home")  # no user accelerate config file can change the launch
    env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    cmd = [
        sys.executable, "-m", "accelerate.commands.launch",  # == the `accelerate launch` console script
        "--multi_gpu", "--num_processes=2", "--num_machines=1", "--mixed_precision=no", "--dynamo_backend=no",
        f"--main_process_port={free_port()}",
        *(script or ["-m", "lerobot.scripts.lerobot_train"]),
        *policy_args,
        "--policy.device=cpu", "--policy.push_to_hub=false",
        f"--dataset.repo_id={data.repo_id}", f"--dataset.root={data.root}",
        f"--steps={STEPS}", f"--save_freq={STEPS // 2}", "--batch_size=4", "--num_workers=0", "--log_freq=1",
        "--wandb.enable=false", f"--output_dir={out}",
    ]  # fmt: skip
    t0 = time.time()
    proc = subprocess.run(
        cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300, check=False
    )
    print(f"accelerate launch {policy_args[0]}: {time.time() - t0:.1f} s")
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-6000:]
    return log


def check_two_process_run(log: str, out: Path) -> tuple[dict, dict]:
    """Both ranks trained, rank 0 alone wrote each checkpoint; return the first and last weights."""
    assert "Effective batch size: 4 x 2 = 8" in log, log[-3000:]
    state = json.loads((out / "checkpoints" / "last" / "training_state" / "training_step.json").read_text())
    assert state == {"step": STEPS, "num_processes": 2, "batch_size": 4}
    assert log.count(f"Checkpoint policy after step {STEPS}") == 1
    saved = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert saved == [f"{STEPS // 2:06d}", f"{STEPS:06d}", "last"]
    first, last = (
        load_file(out / "checkpoints" / d / "pretrained_model" / "model.safetensors") for d in saved[:2]
    )
    assert first.keys() == last.keys()
    assert all(torch.isfinite(v).all() for v in last.values())
    return first, last


@pytest.mark.slow
def test_accelerate_launch_two_cpu_processes(tmp_path, tiny_dataset):
    data = tiny_dataset(state_dim=STATE_DIM, with_camera=True, n_episodes=2, episode_len=10)

    # --- flow_matching: every trainable weight group moves, the checkpoint loads with finite weights
    fm_out = tmp_path / "fm"
    fm_first, fm_last = check_two_process_run(accelerate_train(tmp_path, data, fm_out, *FM_ARGS), fm_out)
    assert not any(k.startswith("module.") for k in fm_last)  # saved through accelerator.unwrap_model
    for prefix in ("unet.", "rgb_encoder."):
        keys = [k for k in fm_last if k.startswith(prefix)]
        assert keys and any(not torch.equal(fm_first[k], fm_last[k]) for k in keys), prefix
    fm_ckpt = fm_out / "checkpoints" / "last" / "pretrained_model"
    fm = FlowMatchingPolicy.from_pretrained(fm_ckpt)
    fm_weights = fm.state_dict()
    assert all(torch.equal(fm_weights[k], v) for k, v in fm_last.items())

    # --- flowmpc on that FM checkpoint: the FM stays frozen, the world model trains, targets follow by EMA
    mpc_out = tmp_path / "flowmpc"
    # same lerobot-train main(), plus a per-rank digest of the trained weights at the end, one file per rank
    digest_dir = tmp_path / "rank_digests"
    digest_dir.mkdir()
    log = accelerate_train(tmp_path, data, mpc_out, *FLOWMPC_ARGS, f"--policy.fm_policy_path={fm_ckpt}",
                           script=[str(Path(__file__).with_name("ddp_rank_digest.py"))],
                           extra_env={"RANK_DIGEST_DIR": str(digest_dir)})
    mpc_first, mpc_last = check_two_process_run(log, mpc_out)
    assert sorted(p.name for p in digest_dir.iterdir()) == ["rank0.txt", "rank1.txt"], log[-3000:]
    digests = [(digest_dir / f"rank{r}.txt").read_text().strip().split(" ", 2)[1:] for r in (0, 1)]
    assert [rank for rank, _ in digests] == ["rank=0", "rank=1"]
    assert digests[0][1] == digests[1][1]  # identical FM, world model and EMA targets on both ranks
    assert digests[0][1].startswith("wrapper=DistributedDataParallel ")
    assert {"fm", "world_model", "world_model/targets"} <= {p.split("=")[0] for p in digests[0][1].split()}
    for k, v in fm_weights.items():
        assert torch.equal(mpc_first[f"fm.{k}"], v) and torch.equal(mpc_last[f"fm.{k}"], v), k
    wm = [k for k in mpc_last if k.startswith("world_model.")]
    online = [k for k in wm if "_target" not in k]
    targets = [k for k in wm if "_target" in k]
    assert online and targets
    assert all(not torch.equal(mpc_first[k], mpc_last[k]) for k in online if k.endswith("weight"))
    assert any(not torch.equal(mpc_first[k], mpc_last[k]) for k in targets)  # update() reached the module

    policy = FlowMPCPolicy.from_pretrained(mpc_out / "checkpoints" / "last" / "pretrained_model")
    loaded = policy.state_dict()
    assert all(torch.equal(loaded[k], v) for k, v in mpc_last.items())
