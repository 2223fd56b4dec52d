"""Configuration of the FlowMPC policy (``--policy.type=flowmpc``).

FlowMPC = a frozen Flow Matching (FM) policy proposing action chunks + a learned world model scoring and
refining them with MPPI. Defaults follow the paper's PickCube setting (state-space world model, H=1,
hidden 512, 2 layers, K=512, K_pi=24, cosine learning-rate schedule); ``FlowMPCConfig.picksingleycb()``
gives the PickSingleYCB setting (latent world model, H=3, hidden 384). Values the paper does not state
(loss weights, number of Q heads, EMA rate, rho, planner internals) are TD-MPC2's defaults.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamConfig
from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig

from lerobot_flowmpc import compat
from lerobot_flowmpc.paths import missing_path_message

from .planner import PlannerConfig, plan_length, planner_rules
from .rerank import RERANK_SCORES

WORLD_MODELS = ("state", "latent")
MODES = ("flowmpc", "mppi", "fm_only", "rerank")
# The trust region's anchor chunk: the FM's own draw, or the chunk rerank mode would choose.
ANCHOR_CHOICES = ("fm", "rerank")


def load_fm_config_dict(fm_policy_path: str) -> dict[str, Any]:
    """Read the FM checkpoint's config (local dir or Hub id) as a JSON-ready dict with its "type"."""
    try:
        fm_cfg = compat.read_policy_config(fm_policy_path)
    except compat.POLICY_CONFIG_ERRORS as e:
        why = missing_path_message(fm_policy_path, "folder") or str(e)
        raise ValueError(
            f"fm_policy_path={fm_policy_path!r} is not a readable FM checkpoint ({why}); pass the "
            "'pretrained_model' folder (or Hub id) of a trained flow_matching policy, e.g. "
            "<lerobot-train output_dir>/checkpoints/last/pretrained_model"
        ) from e
    if fm_cfg.type != "flow_matching":
        raise ValueError(
            f"fm_policy_path={fm_policy_path!r} holds a {fm_cfg.type!r} policy, need flow_matching"
        )
    return compat.policy_config_to_dict(fm_cfg)


def fm_config_from_dict(fm_config: dict[str, Any], device: str | None = None) -> PreTrainedConfig:
    """Rebuild the embedded FM config object (its class must be registered)."""
    d = dict(fm_config)
    if device is not None:
        d["device"] = device
    d["pretrained_path"] = None
    return compat.policy_config_from_dict(d)


@PreTrainedConfig.register_subclass("flowmpc")
@dataclass
class FlowMPCConfig(PreTrainedConfig):
    """FlowMPC: frozen FM proposals + world model + MPPI. See the module docstring."""

    # --- the frozen FM policy ---
    # FM checkpoint (local 'pretrained_model' dir or Hub id); its weights, config and normalizer get embedded.
    fm_policy_path: str | None = None
    # Embedded FM config (filled from fm_policy_path; makes the checkpoint self-contained).
    fm_config: dict[str, Any] | None = None

    # --- world model (paper: "TD-MPC2 Adaptations", "Training Objectives") ---
    # "state": predict x_{t+1} directly from one-step transitions; "latent": TD-MPC2 encoder + H-step unroll.
    world_model: str = "state"
    # Width of every hidden layer (paper: 512 PickCube, 384 PickSingleYCB).
    hidden_dim: int = 512
    # Hidden layers per MLP (paper: 2).
    num_layers: int = 2
    # Latent size of the latent variant (TD-MPC2 uses 512; the paper does not state it).
    latent_dim: int = 128
    # SimNorm group size of the latent variant (TD-MPC2: 8).
    simnorm_dim: int = 8
    # Q heads in the ensemble (TD-MPC2: 5); TD targets take the min over all target heads.
    num_q: int = 5
    # Discount gamma (TD-MPC2's heuristic for 50-step episodes: 0.95).
    gamma: float = 0.95
    # EMA rate of the target networks (TD-MPC2: 0.01).
    tau: float = 0.01
    # Per-step loss down-weighting rho^t over the latent unroll (TD-MPC2: 0.5).
    rho: float = 0.5
    # Treat next.done as terminal (no bootstrap). False suits ManiSkill's time-limited tasks, whose episodes
    # end by truncation: Q then does not have to guess the (unobserved) time left.
    done_is_terminal: bool = False
    # Weight of the dynamics (state) / consistency (latent) loss (TD-MPC2: 20).
    dynamics_coef: float = 20.0
    # Weight of the reward BCE loss (TD-MPC2: 0.1).
    reward_coef: float = 0.1
    # Weight of the Q MSE loss (TD-MPC2: 0.1).
    value_coef: float = 0.1
    # Weight of the pi_BC MSE loss.
    bc_coef: float = 0.5

    # --- planner (paper: "Planning Objective"; TD-MPC2 defaults) ---
    # flowmpc: MPPI over FM proposals + Gaussian samples, first action executed (paper); mppi: no FM
    # proposals; fm_only: FM acts alone; rerank: the world model picks the best of the K_pi FM chunks and
    # its first n_action_steps (the FM's) are executed open-loop.
    mode: str = "flowmpc"
    # Planning horizon H (paper: 1 PickCube, 3 PickSingleYCB); J plans H+1 actions (value_form="paper"),
    # and the latent variant trains on H-step unrolls.
    horizon: int = 1
    # K, trajectories evaluated per MPPI iteration.
    num_samples: int = 512
    # K_pi, trajectories proposed by the FM policy (first H actions of its chunks).
    num_fm_samples: int = 24
    # MPPI iterations per env step.
    iterations: int = 6
    # Elites used in the MPPI update.
    num_elites: int = 64
    # MPPI temperature.
    temperature: float = 0.5
    # Lower bound of the sampling std.
    min_std: float = 0.05
    # Upper bound and initial value of the sampling std.
    max_std: float = 2.0
    # Executed action: "sample_elite" (an elite drawn by MPPI weight, TD-MPC2 eval), "best" (highest J)
    # or "mean" (the MPPI mean).
    action_selection: str = "sample_elite"
    # Reward discount inside the planning score J (1.0: the paper's undiscounted sum).
    planning_discount: float = 1.0
    # Gaussian samples: "zero" (TD-MPC2: warm-start mean, std max_std), "proposals" (one MPPI update over
    # the FM proposals first) or "residual" (N(FM chunk, residual_std^2), then around the elites).
    sampling_init: str = "zero"
    # Std of the residual samples around the FM chunks (sampling_init="residual"; normalized actions).
    residual_std: float = 0.1
    # Planning score: "paper" (sum of H+1 rewards + min over Q heads at x_{H+1}) or "tdmpc2" (H rewards +
    # mean Q at x_H).
    value_form: str = "paper"
    # Penalty on Q-ensemble disagreement in J: J -= uncertainty_coef * std over heads (0: off).
    uncertainty_coef: float = 0.0
    # Trust region (mode flowmpc): every candidate stays within +-trust_radius (normalized actions) of the
    # anchor chunk (anchor_choice), executed as the FM executes its chunks; 0 = the anchor exactly, null =
    # off.
    trust_radius: float | None = None
    # Trust region from the FM's own uncertainty: radius = trust_scale * std of the K_pi proposals per step
    # and coordinate (capped by trust_radius when set); null = off.
    trust_scale: float | None = None
    # Keep the anchor's action unless the planned sequence's J beats the anchor plan's J by this margin
    # (mode flowmpc; a conservative improvement step; null = off).
    anchor_margin: float | None = None
    # The anchor chunk of trust_radius, trust_scale, anchor_margin and hold_reward (mode flowmpc): "fm" (the
    # FM's first draw, its own chunk) or "rerank" (the chunk rerank mode would execute: rerank_score,
    # rerank_top_k, rerank_pool, for the episode's first rerank_chunks chunks, the FM's draw after them).
    anchor_choice: str = "fm"
    # Hold a success the anchor already has: execute the anchor's action where the model predicts its reward
    # r_hat(x_t, a_t) >= hold_reward (mode flowmpc; null = off).
    hold_reward: float | None = None
    # Normalized model-state entries are clipped to [-state_clip, state_clip] (MIN_MAX maps the
    # demonstrations to [-1, 1]; off-data states, e.g. a tilted gripper, can reach 100s); 0 disables.
    state_clip: float = 5.0
    # Rerank mode (and anchor_choice=rerank): actions of each FM chunk rolled out and scored by J (then Q),
    # or compared (consensus); 0 = the FM's n_action_steps, i.e. exactly the part that will be executed.
    rerank_horizon: int = 1
    # Rerank mode (and anchor_choice=rerank): the chunk is drawn uniformly from the rerank_top_k best by
    # rerank_score (1: the best; a hedge against a noisy ranking, whose single best is often noise).
    rerank_top_k: int = 1
    # Rerank mode (and anchor_choice=rerank): rerank_score chooses among the rerank_pool chunks that rank
    # highest by consensus over rerank_horizon actions (the FM's most typical draws; 0: among all).
    rerank_pool: int = 0
    # Rerank mode (and anchor_choice=rerank): what ranks the chunks: "j" (J over rerank_horizon actions),
    # "q" (the Q ensemble at the current state and the chunk's first action, Q_min(x_t, a_t) with
    # value_form=paper; no model rollout), "preference" (rerank_preference; no world model) or "consensus"
    # (the chunks' medoid over rerank_horizon actions; no world model).
    rerank_score: str = "j"
    # Weights of a chunk preference fitted on branched rollouts (first n actions x action dim, step-major;
    # written by benchmarks/fit_chunk_preference.py; null = none).
    rerank_preference: list[float] | None = None
    # Rerank mode (and anchor_choice=rerank): chunks per episode the world model chooses (0: all; n: the
    # first n, then the FM's own draw).
    rerank_chunks: int = 0
    # Std of the Gaussian noise on executed actions in rerank mode during online collection.
    explore_std: float = 0.1
    # Seed of the policy's planner/FM-sampling generator (reseeded by ``policy.seed``).
    seed: int = 0
    # Normalization mode per feature type, applied by LeRobot's normalizer processor steps.
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.MEAN_STD,
            "STATE": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )

    # --- optimisation ---
    # Adam learning rate (TD-MPC2: 3e-4).
    optimizer_lr: float = 3e-4
    # Adam weight decay.
    optimizer_weight_decay: float = 0.0
    # Gradient clipping norm (TD-MPC2: 20).
    optimizer_grad_clip_norm: float = 20.0
    # Cosine schedule warmup steps.
    scheduler_warmup_steps: int = 0
    # Cosine schedule length (scaled down to the run's steps when shorter).
    scheduler_decay_steps: int = 100_000
    # Learning rate at the end of the cosine schedule.
    scheduler_decay_lr: float = 1e-5

    @compat.reports_errors
    def __post_init__(self):
        super().__post_init__()
        # (holds, fields it is about, what must hold): a failure names the fields, their values and the flag.
        checks = [
            (self.world_model in WORLD_MODELS, ("world_model",), f"must be one of {WORLD_MODELS}"),
            (self.mode in MODES, ("mode",), f"must be one of {MODES}"),
            *planner_rules(self),  # the planner's own settings, checked as PlannerConfig checks them
            (self.explore_std >= 0.0, ("explore_std",), "must be >= 0"),
            (self.rerank_horizon >= 0, ("rerank_horizon",), "must be >= 0 (0: the FM's n_action_steps)"),
            (
                1 <= self.rerank_top_k <= max(self.num_fm_samples, 1),
                ("rerank_top_k", "num_fm_samples"),
                "need 1 <= rerank_top_k <= num_fm_samples",
            ),
            (
                self.rerank_pool == 0 or self.rerank_top_k <= self.rerank_pool <= self.num_fm_samples,
                ("rerank_pool", "rerank_top_k", "num_fm_samples"),
                "need rerank_top_k <= rerank_pool <= num_fm_samples (0: off)",
            ),
            (self.rerank_score in RERANK_SCORES, ("rerank_score",), f"must be one of {RERANK_SCORES}"),
            (self.rerank_chunks >= 0, ("rerank_chunks",), "must be >= 0 (0: every chunk)"),
            (self.anchor_choice in ANCHOR_CHOICES, ("anchor_choice",), f"must be one of {ANCHOR_CHOICES}"),
            (
                self.anchor_choice == "fm" or self.mode != "flowmpc" or self.has_anchor,
                ("anchor_choice", "trust_radius", "trust_scale", "anchor_margin", "hold_reward"),
                "the anchor is only used by a constraint: set trust_radius, trust_scale, anchor_margin or "
                "hold_reward, or leave anchor_choice=fm",
            ),
            (
                self.rerank_score != "preference" or bool(self.rerank_preference),
                ("rerank_score", "rerank_preference"),
                "needs the weights: use a checkpoint written by benchmarks/fit_chunk_preference.py",
            ),
            (
                self.mode != "rerank" or self.num_fm_samples >= 1,
                ("mode", "num_fm_samples"),
                "rerank needs num_fm_samples >= 1",
            ),
            (
                self.world_model == "state" or self.horizon >= 1,
                ("world_model", "horizon"),
                "the latent model needs horizon >= 1",
            ),
            (self.hidden_dim >= 1 and self.num_layers >= 1, ("hidden_dim", "num_layers"), "must be >= 1"),
            (self.num_q >= 1, ("num_q",), "must be >= 1"),
            (
                self.latent_dim % self.simnorm_dim == 0,
                ("latent_dim", "simnorm_dim"),
                "latent_dim must be divisible by simnorm_dim",
            ),
            (0.0 < self.gamma <= 1.0, ("gamma",), "must be in (0, 1]"),
            (0.0 < self.tau <= 1.0, ("tau",), "must be in (0, 1]"),
            (0.0 < self.rho <= 1.0, ("rho",), "must be in (0, 1]"),
            (
                0 <= self.num_fm_samples <= self.num_samples,
                ("num_fm_samples", "num_samples"),
                "need 0 <= num_fm_samples <= num_samples",
            ),
        ]
        for holds, names, rule in checks:
            if not holds:
                got = ", ".join(f"{n}={getattr(self, n)!r}" for n in names)
                flags = " / ".join(f"--policy.{n}" for n in names)
                raise ValueError(f"FlowMPCConfig: {got}: {rule}; fix {flags}")
        if self.fm_config is None and self.fm_policy_path:
            self.fm_config = load_fm_config_dict(self.fm_policy_path)
        if self.fm_config is not None:
            # The FM policy's inputs and normalization are FlowMPC's (proposals stay in its distribution).
            self.input_features = compat.config_dict_features(self.fm_config, "input_features")
            if not self.output_features:
                self.output_features = compat.config_dict_features(self.fm_config, "output_features")
            self.normalization_mapping = compat.config_dict_normalization(self.fm_config) or (
                self.normalization_mapping
            )

    # --- presets -------------------------------------------------------------------------------
    @classmethod
    def pickcube(cls, **kwargs) -> FlowMPCConfig:
        """Paper setting for PickCube-v1: state-space world model, H=1, hidden 512, 2 layers."""
        return cls(**{"world_model": "state", "horizon": 1, "hidden_dim": 512, "num_layers": 2, **kwargs})

    @classmethod
    def picksingleycb(cls, **kwargs) -> FlowMPCConfig:
        """Paper setting for PickSingleYCB-v1: latent world model, H=3, hidden 384, 2 layers."""
        return cls(**{"world_model": "latent", "horizon": 3, "hidden_dim": 384, "num_layers": 2, **kwargs})

    # --- derived -------------------------------------------------------------------------------
    @property
    def train_horizon(self) -> int:
        """Transitions per training sample: 1 for the state model (one-step tuples), H for the latent one."""
        return 1 if self.world_model == "state" else self.horizon

    @property
    def has_anchor(self) -> bool:
        """Whether a constraint keeps the planner near an anchor chunk (trust region, margin, hold)."""
        return any(v is not None for v in (self.trust_radius, self.trust_scale, self.anchor_margin,
                                           self.hold_reward))

    @property
    def effective_num_fm_samples(self) -> int:
        return 0 if self.mode == "mppi" else self.num_fm_samples

    def planner_config(self) -> PlannerConfig:
        """The planner's settings: this config's fields of the same names."""
        settings = {f.name: getattr(self, f.name) for f in fields(PlannerConfig)}
        # Predicted states are clipped like the real ones (state model; SimNorm latents are bounded).
        settings["state_clip"] = self.state_clip if self.world_model == "state" else 0.0
        return PlannerConfig(**settings)

    @property
    def plan_length(self) -> int:
        """Actions per planned sequence (H+1 with the paper's J); FM chunks must be at least this long."""
        return plan_length(self.planner_config())

    def get_optimizer_preset(self) -> AdamConfig:
        return AdamConfig(
            lr=self.optimizer_lr,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig:
        return CosineDecayWithWarmupSchedulerConfig(
            num_warmup_steps=self.scheduler_warmup_steps,
            num_decay_steps=self.scheduler_decay_steps,
            peak_lr=self.optimizer_lr,
            decay_lr=self.scheduler_decay_lr,
        )

    def validate_features(self) -> None:
        if self.fm_config is None:
            raise ValueError(
                "FlowMPC needs a trained FM policy: pass "
                "--policy.fm_policy_path=<flow_matching checkpoint dir "
                "or Hub id>"
            )
        if not self.robot_state_feature:
            raise ValueError("FlowMPC needs 'observation.state' among the FM policy's input features")

    # lerobot-train slices: observations [0..T], actions and rewards [0..T-1], T = train_horizon.
    @property
    def observation_delta_indices(self) -> list[int]:
        return list(range(self.train_horizon + 1))

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.train_horizon))

    @property
    def reward_delta_indices(self) -> list[int]:
        return list(range(self.train_horizon))
