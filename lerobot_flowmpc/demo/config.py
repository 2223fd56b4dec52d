"""The demo's options (``DemoConfig``) and its stage sizes, one registered preset each (``--size.type``).

A preset repeats the comment of each size it changes: ``--help`` reads a field's comment where it is defined.

``--size.type=full`` (the default, about 20 minutes on a 2-core CPU), ``toy`` (every stage at a tiny size: a
pipeline check whose numbers mean nothing), ``bench`` (``benchmarks/bench_fm_vs_flowmpc.py``) or ``bench_rgb``
(the same benchmark with ``--obs_mode=rgb``); any
``--size.<field>=<value>`` then changes one size of that preset.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path

import draccus

from lerobot_flowmpc.compat import reports_errors
from lerobot_flowmpc.datasets.collect import EXPERTS
from lerobot_flowmpc.envs.configuration_maniskill import OBS_MODES
from lerobot_flowmpc.policies.flow_matching.configuration_flow_matching import SMALL_CONV_POOLS
from lerobot_flowmpc.policies.flowmpc.configuration_flowmpc import WORLD_MODELS

# Seeds: demonstrations seed .. seed + episodes - 1, online collection 10000+, online evaluation 300000+,
# the reported evaluation 100000+ (validation runs use 200000+).
ONLINE_SEED, ONLINE_EVAL_SEED, EVAL_SEED = 10_000, 300_000, 100_000
# The planner modes the demo trains and evaluates with (a subset of configuration_flowmpc.MODES).
FLOWMPC_MODES = ("flowmpc", "rerank")
# The ManiSkill rewards the world model can learn (its reward head is a BCE on values in [0, 1]).
DEMO_REWARD_MODES = ("sparse", "normalized_dense")
# What the "FlowMPC rerank" row ranks the FM's chunks by (pipeline.RERANK_RULE_FLAGS): j (the checkpoint's
# rerank settings: J over all the FM's chunks) or pool_q (Q_min(x, a_0) among the POOL_Q_SIZE most typical,
# beside the medoid alone as its attribution row).
RERANK_RULES = ("j", "pool_q")
# pool_q's pool: the FM's most typical chunks by consensus that Q chooses among.
POOL_Q_SIZE = 4


def rerank_row_rule(rerank_rule: str | None, obs_mode: str, flowmpc_mode: str, rerank: bool) -> str | None:
    """The rule of the evaluation's rerank row, or None when there is none (``--rerank=false``, or FlowMPC
    itself in rerank mode). Unset: pool_q with the camera, where it was chosen on validation seeds and held
    on held-out ones (docs/results.md, twenty-fifth to twenty-eighth runs); j with the flat state."""
    if rerank_rule not in (None, *RERANK_RULES):
        raise ValueError(f"rerank_rule={rerank_rule!r}: choose one of {RERANK_RULES}; fix --rerank_rule")
    if not (rerank and flowmpc_mode == "flowmpc"):
        return None
    return rerank_rule or ("pool_q" if obs_mode == "rgb" else "j")


@dataclass(frozen=True)
class DemoSize(draccus.ChoiceRegistry):
    """Sizes of every stage."""

    # Expert demonstrations (every episode kept, failed ones too, as in the paper).
    episodes: int = 60
    # SAC expert env steps when --expert=sac trains one (SAC_RECIPE).
    sac_steps: int = 150_000
    # Env steps per episode (PickCube: 50).
    episode_length: int = 50
    # FM gradient steps.
    fm_steps: int = 2000
    # FM batch size.
    fm_batch: int = 32
    # FM U-Net widths.
    fm_down_dims: tuple[int, ...] = (32, 64, 128)
    # FM action chunk length.
    fm_horizon: int = 16
    # Executed actions per FM chunk.
    fm_n_action_steps: int = 4
    # Euler steps per FM chunk.
    fm_inference_steps: int = 10
    # FM learning rate.
    fm_lr: float = 1e-3
    # Side in pixels of the square observation camera (obs_mode=rgb; ManiSkill's default is 128).
    camera_size: int = 64
    # Side of the FM's random training crop of camera frames (center crop at inference); 0: no crop.
    fm_crop: int = 56
    # Channel widths of the FM's small_conv camera encoder (obs_mode=rgb).
    fm_conv_channels: tuple[int, ...] = (32, 64, 64)
    # Side the FM's encoder resizes camera frames to before any crop; 0: no resize.
    fm_resize: int = 0
    # Pooling of the FM's small_conv feature map: "spatial_softmax" or "flatten".
    fm_pool: str = "spatial_softmax"
    # ReLU on the FM's small_conv latent (as in LeRobot's diffusion encoder); false: none.
    fm_out_relu: bool = True
    # Weight of the FM's auxiliary loss regressing the demos' privileged state from z_viz (rgb); 0: off.
    fm_aux_coef: float = 0.0
    # EMA decay of the FM's sampling weights (its --policy.ema_decay, e.g. 0.999); 0: no EMA.
    fm_ema_decay: float = 0.0
    # Store camera frames as h264 video (smaller files); false: PNG images, exactly what the env rendered.
    video: bool = True
    # Offline world-model steps.
    wm_steps: int = 600
    # World-model batch size.
    wm_batch: int = 64
    # World-model MLP width.
    wm_hidden: int = 256
    # Q ensemble size.
    num_q: int = 5
    # K, MPPI samples.
    num_samples: int = 128
    # K_pi, FM proposals.
    num_fm_samples: int = 24
    # MPPI iterations.
    iterations: int = 3
    # MPPI elites.
    num_elites: int = 16
    # lerobot-train dataloader workers (dataset decoding dominates on CPU).
    num_workers: int = 1
    # World-model updates on the preloaded replay before collecting.
    online_warmup: int = 0
    # Online env transitions.
    online_steps: int = 1500
    # Online batch size.
    online_batch: int = 256
    # Parallel envs while collecting online.
    online_envs: int = 10
    # Evaluate the planner every this many online env steps (-1: never).
    online_eval_freq: int = -1
    # Episodes per online evaluation (seeds 300000+).
    online_eval_episodes: int = 20
    # Episodes per evaluated policy.
    eval_episodes: int = 100
    # Episodes per ablation variant (the first seeds of the same range).
    ablation_episodes: int = 50
    # Parallel evaluation envs.
    eval_batch: int = 10

    @reports_errors
    def __post_init__(self) -> None:
        for name in ("fm_down_dims", "fm_conv_channels"):
            object.__setattr__(self, name, tuple(int(d) for d in getattr(self, name)))
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, str):
                continue
            low = -1 if f.name == "online_eval_freq" else 0
            if any(v < low for v in (value if isinstance(value, tuple) else (value,))):
                raise ValueError(f"size.{f.name}={value}: sizes must be >= {low}; fix --size.{f.name}")
        if self.camera_size < 1:
            raise ValueError(f"size.camera_size={self.camera_size}: must be >= 1; fix --size.camera_size")
        seen = self.fm_resize or self.camera_size
        if self.fm_crop > seen:
            raise ValueError(f"size.fm_crop={self.fm_crop} is larger than the {seen}-pixel frames the "
                             "encoder sees; fix --size.fm_crop (0: no crop)")
        if self.fm_ema_decay >= 1:
            raise ValueError(f"size.fm_ema_decay={self.fm_ema_decay}: must be below 1 (e.g. 0.999; 0: no "
                             "EMA); fix --size.fm_ema_decay")
        if self.fm_pool not in SMALL_CONV_POOLS:
            raise ValueError(f"size.fm_pool={self.fm_pool!r}: choose one of {SMALL_CONV_POOLS}; fix "
                             "--size.fm_pool")


@DemoSize.register_subclass("full")
@dataclass(frozen=True)
class FullSize(DemoSize):
    """The default: about 20 minutes on a 2-core CPU (``make demo``)."""


@DemoSize.register_subclass("toy")
@dataclass(frozen=True)
class ToySize(DemoSize):
    """Every stage at a tiny size: checks the pipeline in a few minutes; its numbers mean nothing."""

    # Expert demonstrations (every episode kept, failed ones too, as in the paper).
    episodes: int = 2
    # SAC expert env steps when --expert=sac trains one (SAC_RECIPE).
    sac_steps: int = 40
    # Env steps per episode (PickCube: 50).
    episode_length: int = 6
    # FM gradient steps.
    fm_steps: int = 2
    # FM batch size.
    fm_batch: int = 4
    # FM U-Net widths.
    fm_down_dims: tuple[int, ...] = (16, 32)
    # FM action chunk length.
    fm_horizon: int = 4
    # Executed actions per FM chunk.
    fm_n_action_steps: int = 2
    # Euler steps per FM chunk.
    fm_inference_steps: int = 2
    # Offline world-model steps.
    wm_steps: int = 2
    # World-model batch size.
    wm_batch: int = 4
    # World-model MLP width.
    wm_hidden: int = 32
    # Q ensemble size.
    num_q: int = 2
    # K, MPPI samples.
    num_samples: int = 16
    # K_pi, FM proposals.
    num_fm_samples: int = 4
    # MPPI iterations.
    iterations: int = 1
    # MPPI elites.
    num_elites: int = 4
    # lerobot-train dataloader workers (dataset decoding dominates on CPU).
    num_workers: int = 0
    # World-model updates on the preloaded replay before collecting.
    online_warmup: int = 2
    # Online env transitions.
    online_steps: int = 6
    # Online batch size.
    online_batch: int = 4
    # Parallel envs while collecting online.
    online_envs: int = 2
    # Evaluate the planner every this many online env steps (-1: never).
    online_eval_freq: int = 6
    # Episodes per online evaluation (seeds 300000+).
    online_eval_episodes: int = 2
    # Episodes per evaluated policy.
    eval_episodes: int = 2
    # Episodes per ablation variant (the first seeds of the same range).
    ablation_episodes: int = 2
    # Parallel evaluation envs.
    eval_batch: int = 2


@DemoSize.register_subclass("bench")
@dataclass(frozen=True)
class BenchSize(DemoSize):
    """``benchmarks/bench_fm_vs_flowmpc.py``: 8000 online env steps with a success curve every 1000 (20
    episodes), 400 evaluation episodes per policy, 50 per ablation."""

    # Online env transitions.
    online_steps: int = 8000
    # Evaluate the planner every this many online env steps (-1: never).
    online_eval_freq: int = 1000
    # Episodes per evaluated policy.
    eval_episodes: int = 400


@DemoSize.register_subclass("bench_rgb")
@dataclass(frozen=True)
class RgbBenchSize(DemoSize):
    """``benchmarks/bench_fm_vs_flowmpc.py --obs_mode=rgb --size.type=bench_rgb``: the camera pipeline with
    ManiSkill's 128x128 camera, PNG frames and no crop (the camera is fixed, so where the cube is in the frame
    is where it is on the table), an FM encoder that resizes to 64x64 and flattens its feature map (a spatial
    softmax one collapsed to a constant latent, docs/results.md), more demonstrations than the state one, 8000
    FM updates (two trainings above their 4000-update ones on validation seeds, docs/results.md, fourteenth
    run), its 8000 online env steps without the success curve (chosen on validation seeds over 2000 and 4000),
    200 evaluation episodes per policy."""

    # Expert demonstrations (every episode kept, failed ones too, as in the paper).
    episodes: int = 200
    # FM gradient steps.
    fm_steps: int = 8000
    # FM batch size.
    fm_batch: int = 64
    # Side in pixels of the square observation camera (obs_mode=rgb; ManiSkill's default is 128).
    camera_size: int = 128
    # Side of the FM's random training crop of camera frames (center crop at inference); 0: no crop.
    fm_crop: int = 0
    # Channel widths of the FM's small_conv camera encoder (obs_mode=rgb).
    fm_conv_channels: tuple[int, ...] = (16, 32, 32)
    # Side the FM's encoder resizes camera frames to before any crop; 0: no resize.
    fm_resize: int = 64
    # Pooling of the FM's small_conv feature map: "spatial_softmax" or "flatten".
    fm_pool: str = "flatten"
    # ReLU on the FM's small_conv latent (as in LeRobot's diffusion encoder); false: none.
    fm_out_relu: bool = False
    # Store camera frames as h264 video (smaller files); false: PNG images, exactly what the env rendered.
    video: bool = False
    # Online env transitions.
    online_steps: int = 8000
    # Episodes per evaluated policy.
    eval_episodes: int = 200


FULL, TOY, BENCH, BENCH_RGB = FullSize(), ToySize(), BenchSize(), RgbBenchSize()


@dataclass
class DemoConfig:
    """``python -m lerobot_flowmpc.demo``: every stage of the pipeline into one new folder."""

    # New folder for everything; None: outputs/demo/<time>.
    output_dir: Path | None = None
    # Stage sizes: --size.type=full|toy|bench|bench_rgb, then --size.<field>=<value> (--size.fm_steps=300).
    size: DemoSize = field(default_factory=FullSize)
    # ManiSkill task (PickSingleYCB-v1 needs ManiSkill's YCB assets or the stand-in set: envs/ycb_standin.py).
    task: str = "PickCube-v1"
    # Env and dataset observations: state (ManiSkill's flat state) or rgb (camera + proprioception).
    obs_mode: str = "state"
    # Seed of demonstrations and training.
    seed: int = 0
    # Reward of the demonstrations and the online phase: sparse (binary success, the paper's) or
    # normalized_dense (ManiSkill's shaped reward in [0, 1], 1 at success; not the paper's).
    reward_mode: str = "sparse"
    # Demonstrator: scripted (privileged) or sac (the paper's; trained first unless --expert_path is given).
    expert: str = "scripted"
    # Trained SAC run folder (flowmpc-train-sac --output_dir) for --expert=sac.
    expert_path: Path | None = None
    # FlowMPC world model: state (x = [s, z_viz] predicted directly) or latent (TD-MPC2-style encoder).
    world_model: str = "state"
    # Planning horizon H (the paper: 1 with the state model on PickCube, 3 with the latent one on YCB).
    horizon: int = 1
    # FlowMPC planner: flowmpc (the paper's MPPI, with PLANNER_FLAGS) or rerank (best of the FM chunks).
    flowmpc_mode: str = "flowmpc"
    # Also evaluate mppi (no FM proposals), the offline world model and the planner without its constraint.
    ablations: bool = False
    # With --flowmpc_mode=flowmpc, also evaluate the online checkpoint in rerank mode.
    rerank: bool = True
    # Rerank row: j (best FM chunk by J), pool_q (Q among the 4 most typical, + medoid); None: by obs_mode.
    rerank_rule: str | None = None
    # With --flowmpc_mode=flowmpc, also evaluate the FM through the planner (trust_radius=0), same seeds.
    control: bool = False
    # Do not echo the training commands' output (logs/ keeps it).
    quiet: bool = False
    # flowmpc-eval processes at once, each policy's seeds split over them (0: one per core; 1: in-process).
    eval_jobs: int = 0
    # First seed of the evaluation episodes (the held-out range 100000-299999: its own seed, seed + 1, ...).
    eval_seed: int = EVAL_SEED

    @reports_errors
    def __post_init__(self) -> None:
        choices = (("obs_mode", OBS_MODES), ("expert", EXPERTS), ("flowmpc_mode", FLOWMPC_MODES),
                   ("world_model", WORLD_MODELS), ("reward_mode", DEMO_REWARD_MODES))
        for name, allowed in choices:
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}={getattr(self, name)!r}: choose one of {allowed}; fix --{name}")
        rule = rerank_row_rule(self.rerank_rule, self.obs_mode, self.flowmpc_mode, self.rerank)
        if self.rerank_rule is not None and rule is None:
            raise ValueError(f"rerank_rule={self.rerank_rule!r} sets the rerank row, which runs only with "
                             "--flowmpc_mode=flowmpc --rerank=true: add those or drop --rerank_rule")
        if rule == "pool_q" and self.size.num_fm_samples < POOL_Q_SIZE:
            raise ValueError(f"size.num_fm_samples={self.size.num_fm_samples}: the pool_q rerank row chooses "
                             f"among {POOL_Q_SIZE} FM chunks; raise --size.num_fm_samples or pass "
                             "--rerank_rule=j")
        if self.expert_path is not None and self.expert != "sac":
            raise ValueError("--expert_path is only used with --expert=sac: add --expert=sac or drop it")
        if self.horizon < 1:
            raise ValueError(f"horizon={self.horizon}: must be >= 1; fix --horizon")
        if self.control and self.flowmpc_mode != "flowmpc":
            raise ValueError(f"--control=true is the paper's planner with trust_radius=0, but flowmpc_mode="
                             f"{self.flowmpc_mode!r}: add --flowmpc_mode=flowmpc or drop --control")
        if self.eval_jobs < 0:
            raise ValueError(f"eval_jobs={self.eval_jobs}: must be >= 0; fix --eval_jobs")
        last = self.eval_seed + self.size.eval_episodes - 1
        if self.eval_seed < EVAL_SEED or last >= ONLINE_EVAL_SEED:
            raise ValueError(f"eval_seed={self.eval_seed}: the evaluation seeds {self.eval_seed}-{last} must "
                             f"lie in {EVAL_SEED}-{ONLINE_EVAL_SEED - 1}, apart from the demonstrations' and "
                             f"the online phase's ({ONLINE_SEED}+, {ONLINE_EVAL_SEED}+); fix --eval_seed")
        if self.size.fm_aux_coef > 0 and self.obs_mode != "rgb":
            raise ValueError(f"size.fm_aux_coef={self.size.fm_aux_coef} regresses the privileged state from "
                             "the camera latent: add --obs_mode=rgb or drop --size.fm_aux_coef")


__all__ = ["BENCH", "BENCH_RGB", "FULL", "POOL_Q_SIZE", "RERANK_RULES", "TOY", "BenchSize", "DemoConfig",
           "DemoSize", "FullSize", "RgbBenchSize", "ToySize", "rerank_row_rule"]
