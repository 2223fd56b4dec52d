"""Configuration of the Flow Matching (FM) policy, ``--policy.type=flow_matching``.

Defaults are GPU-sized and follow the Diffusion Policy recipe the paper builds on (ResNet18 visual encoder
with spatial softmax, 1D temporal U-Net with down_dims 256/512/1024). ``configs/fm_pickcube_*_cpu.json`` hold
small presets for CPU training (see ``configs/fm_pickcube_cpu.md``).
"""

from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamConfig
from lerobot.optim.schedulers import CosineAnnealingWithWarmupSchedulerConfig
from lerobot.utils.constants import OBS_IMAGES

from lerobot_flowmpc import compat

TIME_SAMPLINGS = ("uniform", "beta")
SMALL_CONV_BACKBONE = "small_conv"
SMALL_CONV_POOLS = ("spatial_softmax", "flatten")


@PreTrainedConfig.register_subclass("flow_matching")
@dataclass
class FlowMatchingConfig(PreTrainedConfig):
    """Flow Matching policy over action chunks, conditioned on state and an optional visual latent.

    Time convention: t=1 is noise, t=0 is data (see ``modeling_flow_matching``).
    Inputs: ``observation.state`` (required), zero or more ``observation.images.<camera>`` (all the same
    shape), optionally ``observation.environment_state`` (used only when ``use_env_state``).
    Output: ``action``.
    """

    # --- Inputs / output structure ---
    # Number of observation frames the policy conditions on (delta indices -(n_obs_steps-1) .. 0).
    n_obs_steps: int = 2
    # Length of the predicted action chunk (delta indices 0 .. horizon-1, starting at the current step).
    horizon: int = 16
    # Number of actions of each predicted chunk executed before the policy predicts again.
    n_action_steps: int = 8
    # Normalization per feature type: state and action MIN_MAX (actions in [-1, 1]), images MEAN_STD.
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.MEAN_STD,
            "STATE": NormalizationMode.MIN_MAX,
            "ENV": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )
    # Frames at the end of each episode never used as a sample start (padded actions are masked anyway).
    drop_n_last_frames: int = 0
    # Also condition on observation.environment_state (privileged state) when the dataset has it.
    use_env_state: bool = False
    # Weight of an auxiliary training loss: a linear head regresses the dataset's privileged
    # observation.environment_state (min-max normalized) from z_viz; never an input. 0: off.
    aux_env_state_coef: float = 0.0
    # Width of that regressed state; set from the dataset when training starts (0: no auxiliary head).
    aux_env_state_dim: int = 0
    # Camera names the deployment env provides (e.g. ["base_camera"]); when set, training fails early if the
    # dataset's cameras differ. None accepts whatever cameras the dataset has.
    camera_names: list[str] | None = None

    # --- Visual encoder ---
    # "resnet18"/"resnet34"/... (torchvision, through LeRobot's DiffusionRgbEncoder) or "small_conv" (CPU).
    vision_backbone: str = "resnet18"
    # Torchvision weights name for the ResNet backbone; None (default) trains from scratch, no download.
    pretrained_backbone_weights: str | None = None
    # Replace BatchNorm by GroupNorm in the ResNet backbone (recommended without pretrained weights).
    use_group_norm: bool = True
    # (H, W) to resize images to before cropping; None keeps the dataset resolution.
    resize_shape: tuple[int, int] | None = None
    # (H, W) crop size; random crop in training, center crop at inference; None disables cropping.
    crop_shape: tuple[int, int] | None = None
    # Random crop while training (else center crop always).
    crop_is_random: bool = True
    # Number of spatial-softmax keypoints; the per-camera latent has 2 * this many features.
    spatial_softmax_num_keypoints: int = 32
    # One encoder per camera (True) or one shared encoder (False).
    use_separate_rgb_encoder_per_camera: bool = True
    # Channel widths of the small_conv backbone (each layer is a 3x3 conv; the first two have stride 2).
    small_conv_channels: tuple[int, ...] = (32, 64, 64)
    # small_conv feature pooling: "spatial_softmax" (keypoints) or "flatten" (a Linear over the whole map).
    small_conv_pool: str = "spatial_softmax"
    # ReLU on the small_conv latent (as in LeRobot's diffusion encoder); False: no latent dim stuck at 0.
    small_conv_out_relu: bool = True

    # --- Velocity U-Net (LeRobot's DiffusionConditionalUnet1d) ---
    # Channel widths of the U-Net stages; the horizon must be divisible by 2 ** (len(down_dims) - 1).
    down_dims: tuple[int, ...] = (256, 512, 1024)
    # Temporal kernel size of the U-Net convolutions.
    kernel_size: int = 5
    # GroupNorm groups in the U-Net blocks.
    n_groups: int = 8
    # Width of the sinusoidal + MLP embedding of the flow time.
    time_embed_dim: int = 128
    # The flow time t in [0, 1] is multiplied by this before the sinusoidal embedding (the U-Net's embedding
    # was designed for integer diffusion steps 0..99; 100 spreads t over the same range).
    time_embed_scale: float = 100.0
    # FiLM with scale and bias (True) or bias only (False).
    use_film_scale_modulation: bool = True
    # Recompute U-Net blocks in the backward pass to save activation memory.
    gradient_checkpointing: bool = False

    # --- Flow matching ---
    # Training time distribution: "uniform" on [0, 1] or "beta" (t = Beta(a, b) * scale + offset, pi0-style).
    time_sampling: str = "uniform"
    # Beta(alpha, beta) alpha of the "beta" time sampling (alpha > beta puts more weight near noise).
    time_beta_alpha: float = 1.5
    # Beta(alpha, beta) beta of the "beta" time sampling.
    time_beta_beta: float = 1.0
    # Scale of the affine map of the Beta sample onto [offset, offset + scale].
    time_beta_scale: float = 0.999
    # Offset of that map (keeps t away from exactly 0).
    time_beta_offset: float = 0.001
    # Euler steps from t=1 to t=0 at inference.
    num_inference_steps: int = 10
    # Clamp sampled (normalized) actions to [-clip_sample_range, clip_sample_range]; None disables it.
    clip_sample_range: float | None = 1.0

    # --- Training presets ---
    # Adam learning rate (peak of the warmup + cosine schedule).
    optimizer_lr: float = 1e-4
    # Adam betas.
    optimizer_betas: tuple[float, float] = (0.95, 0.999)
    # Adam epsilon.
    optimizer_eps: float = 1e-8
    # Adam weight decay.
    optimizer_weight_decay: float = 1e-6
    # Linear warmup steps of the cosine schedule (cosine decays to 0 at the last training step).
    scheduler_warmup_steps: int = 500
    # EMA decay of the weights eval mode (sampling) runs, updated every optimizer step (e.g. 0.999); 0: off
    ema_decay: float = 0.0

    @compat.reports_errors
    def __post_init__(self) -> None:
        super().__post_init__()
        if self.n_obs_steps < 1:
            raise ValueError(f"n_obs_steps must be >= 1, got {self.n_obs_steps}.")
        if self.aux_env_state_coef < 0 or self.aux_env_state_dim < 0:
            raise ValueError(f"aux_env_state_coef={self.aux_env_state_coef} and aux_env_state_dim="
                             f"{self.aux_env_state_dim} must be >= 0 (0: no auxiliary loss).")
        if self.aux_env_state_coef > 0 and self.use_env_state:
            raise ValueError("aux_env_state_coef > 0 regresses the environment state that use_env_state=true "
                             "reads as an input: drop --policy.aux_env_state_coef or --policy.use_env_state.")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1) (0: no EMA; e.g. 0.999), got {self.ema_decay}.")
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}.")
        if not 1 <= self.n_action_steps <= self.horizon:
            raise ValueError(
                f"n_action_steps must be in [1, horizon={self.horizon}], got {self.n_action_steps}."
            )
        if len(self.down_dims) < 1:
            raise ValueError(f"down_dims needs at least one stage, got {self.down_dims}.")
        factor = 2 ** (len(self.down_dims) - 1)
        if self.horizon % factor != 0:
            raise ValueError(
                f"horizon={self.horizon} must be divisible by 2 ** (len(down_dims) - 1) = {factor} "
                f"(down_dims={self.down_dims}); change horizon or use fewer U-Net stages."
            )
        for dim in self.down_dims:
            if dim % self.n_groups != 0:
                raise ValueError(f"every down_dims entry must be divisible by n_groups={self.n_groups}, "
                                 f"got {self.down_dims}.")
        if self.time_embed_dim < 4 or self.time_embed_dim % 2 != 0:
            raise ValueError(f"time_embed_dim must be an even number >= 4, got {self.time_embed_dim}.")
        if self.time_sampling not in TIME_SAMPLINGS:
            raise ValueError(f"time_sampling must be one of {TIME_SAMPLINGS}, got {self.time_sampling!r}.")
        if self.time_beta_alpha <= 0 or self.time_beta_beta <= 0:
            raise ValueError(
                f"time_beta_alpha and time_beta_beta must be > 0, got "
                f"({self.time_beta_alpha}, {self.time_beta_beta})."
            )
        if not (0 <= self.time_beta_offset and self.time_beta_offset + self.time_beta_scale <= 1
                and self.time_beta_scale > 0):
            raise ValueError(
                f"time_beta_offset + [0, time_beta_scale] must lie in [0, 1], got offset="
                f"{self.time_beta_offset}, scale={self.time_beta_scale}."
            )
        if self.num_inference_steps < 1:
            raise ValueError(f"num_inference_steps must be >= 1, got {self.num_inference_steps}.")
        if self.clip_sample_range is not None and self.clip_sample_range <= 0:
            raise ValueError(f"clip_sample_range must be > 0 or None, got {self.clip_sample_range}.")
        if self.vision_backbone != SMALL_CONV_BACKBONE and not self.vision_backbone.startswith("resnet"):
            raise ValueError(
                f"vision_backbone must be a torchvision ResNet name or {SMALL_CONV_BACKBONE!r}, "
                f"got {self.vision_backbone!r}."
            )
        if self.pretrained_backbone_weights and self.use_group_norm:
            raise ValueError(
                "use_group_norm=True would discard the BatchNorm statistics of pretrained_backbone_weights="
                f"{self.pretrained_backbone_weights!r}; set use_group_norm=false or drop the weights."
            )
        for name in ("resize_shape", "crop_shape"):
            shape = getattr(self, name)
            if shape is not None and (len(shape) != 2 or any(d <= 0 for d in shape)):
                raise ValueError(f"{name} must be a pair of positive integers or None, got {shape}.")
        if self.spatial_softmax_num_keypoints < 1:
            raise ValueError(
                f"spatial_softmax_num_keypoints must be >= 1, got {self.spatial_softmax_num_keypoints}."
            )
        if len(self.small_conv_channels) < 2 or any(c < 1 for c in self.small_conv_channels):
            raise ValueError(
                f"small_conv_channels needs >= 2 positive widths, got {self.small_conv_channels}."
            )
        if self.small_conv_pool not in SMALL_CONV_POOLS:
            raise ValueError(
                f"small_conv_pool must be one of {SMALL_CONV_POOLS}, got {self.small_conv_pool!r}."
            )
        if self.drop_n_last_frames < 0:
            raise ValueError(f"drop_n_last_frames must be >= 0, got {self.drop_n_last_frames}.")

    def get_optimizer_preset(self) -> AdamConfig:
        return AdamConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
        )

    def get_scheduler_preset(self) -> CosineAnnealingWithWarmupSchedulerConfig:
        return CosineAnnealingWithWarmupSchedulerConfig(num_warmup_steps=self.scheduler_warmup_steps)

    def validate_features(self) -> None:
        """Check the dataset/env features against the config; raise ValueError naming the fix."""
        if self.action_feature is None:
            raise ValueError(
                "The flow_matching policy needs an 'action' feature, but the dataset has none (output "
                f"features: {sorted(self.output_features or {})}); record actions under the key 'action'."
            )
        if len(self.action_feature.shape) != 1:
            raise ValueError(
                f"'action' must be a 1-D vector per step, got shape {self.action_feature.shape}."
            )
        if self.robot_state_feature is None:
            raise ValueError(
                "The flow_matching policy needs an 'observation.state' feature, but the inputs are "
                f"{sorted(self.input_features or {})}; record the proprioceptive state as "
                "'observation.state'."
            )
        images = self.image_features
        if self.camera_names is not None:
            expected = {f"{OBS_IMAGES}.{name}" for name in self.camera_names}
            if set(images) != expected:
                raise ValueError(
                    f"Camera mismatch: the policy expects {sorted(expected)} (camera_names="
                    f"{self.camera_names}) but the dataset provides {sorted(images)}; record the env's "
                    "cameras or set --policy.camera_names (or --rename_map) to match."
                )
        if images:
            first_key, first = next(iter(images.items()))
            for key, ft in images.items():
                if ft.shape != first.shape:
                    raise ValueError(
                        f"All cameras must have one shape: {key} is {ft.shape} but {first_key} is "
                        f"{first.shape}."
                    )
            if len(first.shape) != 3:
                raise ValueError(f"Images must be (C, H, W), got {first.shape} for {first_key}.")
            if self.crop_shape is not None:
                h, w = self.resize_shape if self.resize_shape is not None else first.shape[1:]
                if self.crop_shape[0] > h or self.crop_shape[1] > w:
                    raise ValueError(
                        f"crop_shape={self.crop_shape} does not fit in the (resized) images of size "
                        f"{(h, w)}; choose a smaller crop_shape."
                    )

    @property
    def observation_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_obs_steps, 1))

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.horizon))

    @property
    def reward_delta_indices(self) -> None:
        return None
