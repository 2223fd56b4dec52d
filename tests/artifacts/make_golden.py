"""Regenerate the golden checkpoints of both policies and their outputs on a fixed batch.

    python tests/artifacts/make_golden.py

rewrites ``tests/artifacts/flow_matching/`` and ``tests/artifacts/flowmpc/``, each holding what
``save_pretrained`` writes (``config.json``, ``model.safetensors``) for a tiny policy built with fixed seeds
on the CPU, and ``golden.safetensors``: the fixed inputs (``input.*``) and what the policy computes from them
(``output.*``). ``tests/test_golden.py`` loads the checkpoints with ``from_pretrained`` and checks both the
format and the outputs. Regenerate only when a change of the checkpoint format or of the numbers is meant,
and say which and why in the commit message.

- flow_matching (state + one 12x12 camera): ``sample_action_chunks`` with a seeded generator, and the loss
  (mean and per sample) of ``forward`` with a seeded generator, in eval mode (center crop).
- flowmpc (latent world model, H=2, on the FM checkpoint above, which it embeds): the world-model losses of
  ``forward`` on a 2-step training slice, and one ``plan`` call (FM proposals and MPPI, one seeded
  generator) from a 2-frame observation history.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

import torch
from safetensors.torch import save_file

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

HERE = Path(__file__).resolve().parent
FM_DIR, FLOWMPC_DIR = HERE / "flow_matching", HERE / "flowmpc"
GOLDEN = "golden.safetensors"
CAM = f"{OBS_IMAGES}.base_camera"
D_S, D_A, IMG, B = 5, 3, 12, 2
WEIGHT_SEED, INPUT_SEED, CALL_SEED = 0, 1, 2
NUM_CHUNKS = 3  # FM samples per observation


def fm_config():
    from lerobot_flowmpc.policies.flow_matching.configuration_flow_matching import FlowMatchingConfig

    return FlowMatchingConfig(
        device="cpu",
        input_features={
            OBS_STATE: PolicyFeature(FeatureType.STATE, (D_S,)),
            CAM: PolicyFeature(FeatureType.VISUAL, (3, IMG, IMG)),
        },
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, (D_A,))},
        n_obs_steps=2,
        horizon=4,
        n_action_steps=2,
        down_dims=(8, 16),
        kernel_size=3,
        n_groups=4,
        time_embed_dim=8,
        vision_backbone="small_conv",
        small_conv_channels=(4, 4),
        spatial_softmax_num_keypoints=2,
        crop_shape=(10, 10),
        num_inference_steps=3,
        push_to_hub=False,
    )


def flowmpc_config(fm_path: Path):
    from lerobot_flowmpc.policies.flowmpc.configuration_flowmpc import FlowMPCConfig

    return FlowMPCConfig(
        fm_policy_path=str(fm_path),
        device="cpu",
        world_model="latent",
        horizon=2,
        hidden_dim=16,
        num_layers=1,
        latent_dim=8,
        simnorm_dim=4,
        num_q=2,
        num_samples=16,
        num_fm_samples=4,
        num_elites=4,
        iterations=2,
        push_to_hub=False,
    )


def _images(g: torch.Generator, *shape: int) -> torch.Tensor:
    return torch.randn(*shape, 3, IMG, IMG, generator=g)


def fm_inputs() -> dict[str, torch.Tensor]:
    """A normalized training batch: 2 observation frames, 4-step action chunks (sample 1: last 2 padded)."""
    g = torch.Generator().manual_seed(INPUT_SEED)
    pad = torch.zeros(B, 4, dtype=torch.bool)
    pad[1, 2:] = True
    return {
        OBS_STATE: torch.rand(B, 2, D_S, generator=g) * 2 - 1,
        CAM: _images(g, B, 2),
        ACTION: torch.rand(B, 4, D_A, generator=g) * 2 - 1,
        "action_is_pad": pad,
    }


def flowmpc_inputs() -> dict[str, torch.Tensor]:
    """A normalized 2-step training slice (sample 1 ends after its first step) and a 2-frame history."""
    g = torch.Generator().manual_seed(INPUT_SEED)
    obs_pad = torch.zeros(B, 3, dtype=torch.bool)
    obs_pad[1, 2] = True
    return {
        OBS_STATE: torch.rand(B, 3, D_S, generator=g) * 2 - 1,
        CAM: _images(g, B, 3),
        ACTION: torch.rand(B, 2, D_A, generator=g) * 2 - 1,
        "next.reward": torch.tensor([[0.0, 1.0], [1.0, 0.0]]),
        "next.done": torch.tensor([[False, False], [False, True]]),
        f"{OBS_STATE}_is_pad": obs_pad,
        "action_is_pad": torch.zeros(B, 2, dtype=torch.bool),
        "history.state": torch.rand(B, 2, D_S, generator=g) * 2 - 1,
        "history.image": _images(g, B, 2),
    }


def fm_outputs(policy, inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """What tests/test_golden.py compares; ``policy`` comes from ``from_pretrained`` (eval mode)."""
    obs = {OBS_STATE: inputs[OBS_STATE], CAM: inputs[CAM]}
    chunks = policy.sample_action_chunks(obs, NUM_CHUNKS, generator=torch.Generator().manual_seed(CALL_SEED))
    with torch.no_grad():
        loss, info = policy(inputs, generator=torch.Generator().manual_seed(CALL_SEED))
        per_sample, _ = policy(inputs, reduction="none", generator=torch.Generator().manual_seed(CALL_SEED))
    return {"chunks": chunks, "loss": loss, "loss_per_sample": per_sample}


def flowmpc_outputs(policy, inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """World-model losses of ``forward`` and one ``plan`` call; ``policy`` comes from ``from_pretrained``."""
    from lerobot_flowmpc.policies.flowmpc.planner import plan

    batch = {k: v for k, v in inputs.items() if not k.startswith("history.")}
    policy.train()  # as lerobot-train calls it (the FM stays in eval mode)
    with torch.no_grad():
        loss, info = policy(batch)
    policy.eval()
    hist = {OBS_STATE: inputs["history.state"], CAM: inputs["history.image"]}
    x = policy.model_states({k: v[:, -1] for k, v in hist.items()})[:, 0]  # (B, Dx) of the current frame
    g = torch.Generator().manual_seed(CALL_SEED)
    proposals = policy.fm.sample_action_chunks(hist, policy.config.num_fm_samples, generator=g)
    action, mean = plan(policy.world_model, x, proposals, None, policy.config.planner_config(), g)
    out = {"loss": loss, "x": x, "proposals": proposals, "action": action, "mean": mean}
    out.update({f"info.{k}": torch.tensor(v) for k, v in sorted(info.items())})
    return out


def _write(directory: Path, policy, inputs: dict, outputs: dict) -> None:
    if directory.exists():
        shutil.rmtree(directory)
    policy.save_pretrained(directory)
    tensors = {f"input.{k}": v.contiguous() for k, v in inputs.items()}
    tensors.update({f"output.{k}": v.detach().contiguous() for k, v in outputs.items()})
    save_file(tensors, str(directory / GOLDEN), metadata={"made_with": f"torch {torch.__version__}"})


def main() -> None:
    import lerobot_flowmpc  # noqa: F401  (registers the policy types)
    from lerobot_flowmpc.policies.flow_matching.modeling_flow_matching import FlowMatchingPolicy
    from lerobot_flowmpc.policies.flowmpc.modeling_flowmpc import FlowMPCPolicy

    torch.set_num_threads(1)
    torch.manual_seed(WEIGHT_SEED)
    fm = FlowMatchingPolicy(fm_config())
    inputs = fm_inputs()
    with tempfile.TemporaryDirectory() as tmp:  # outputs from the saved checkpoint, as the test computes them
        fm.save_pretrained(tmp)
        loaded = FlowMatchingPolicy.from_pretrained(tmp, strict=True)
        _write(FM_DIR, fm, inputs, fm_outputs(loaded, inputs))

    torch.manual_seed(WEIGHT_SEED)
    mpc = FlowMPCPolicy(flowmpc_config(FM_DIR))
    mpc.config.fm_policy_path = None  # the FM is embedded; no path of this machine in the checkpoint
    mpc.config.fm_config["pretrained_path"] = None
    inputs = flowmpc_inputs()
    with tempfile.TemporaryDirectory() as tmp:
        mpc.save_pretrained(tmp)
        loaded = FlowMPCPolicy.from_pretrained(tmp)
        _write(FLOWMPC_DIR, mpc, inputs, flowmpc_outputs(loaded, inputs))
    for d in (FM_DIR, FLOWMPC_DIR):
        sizes = {p.name: p.stat().st_size for p in sorted(d.iterdir())}
        print(f"{d.relative_to(HERE.parents[1])}: {sizes}", file=sys.stderr)


if __name__ == "__main__":
    main()
