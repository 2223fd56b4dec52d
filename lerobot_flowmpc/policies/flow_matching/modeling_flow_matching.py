"""Flow Matching (FM) policy over action chunks (stage 3 of FlowMPC), ``--policy.type=flow_matching``.

Time convention (the one of ``lerobot.policies.common.flow_matching``, used everywhere in this package):
t=1 is pure noise, t=0 is data. With a = normalized action chunk (horizon, action_dim) and n ~ N(0, I):

    x_t = t * n + (1 - t) * a                      (linear probability path, Lipman et al. 2023)
    u   = dx_t / dt = n - a                        (regression target of the velocity network)
    loss = || v_theta(x_t, t | obs) - u ||^2       (masked where ``action_is_pad``)

Sampling integrates dx/dt = v_theta from t=1 (noise) to t=0 with ``num_inference_steps`` forward-Euler steps
(``lerobot.policies.common.flow_matching.euler_integrate``: dt = -1/N, x <- x + dt * v).

The velocity network is LeRobot's ``DiffusionConditionalUnet1d``. Its timestep input goes through a sinusoidal
embedding designed for integer diffusion steps 0..99, so it receives ``t * time_embed_scale`` (default 100).
The global conditioning vector concatenates, for each of the ``n_obs_steps`` frames, the normalized state, the
per-frame visual latent z_viz (``encode_observations``) and, optionally, the environment state.
"""

import logging
from collections import deque
from types import SimpleNamespace

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from lerobot.policies.common.flow_matching import euler_integrate, sample_time_beta
from lerobot.policies.diffusion.modeling_diffusion import DiffusionConditionalUnet1d
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import get_dtype_from_parameters, populate_queues
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

from .. import checks
from .chunks import fit_obs_steps, repeat_last_valid
from .configuration_flow_matching import FlowMatchingConfig
from .ema import WeightsEMA, has_saved_ema
from .rgb_encoder import make_rgb_encoder

ACTION_IS_PAD = "action_is_pad"


def _unet_view(config: FlowMatchingConfig) -> SimpleNamespace:
    """The attributes ``DiffusionConditionalUnet1d`` reads, under the names it expects."""
    return SimpleNamespace(
        diffusion_step_embed_dim=config.time_embed_dim,
        action_feature=config.action_feature,
        down_dims=tuple(config.down_dims),
        kernel_size=config.kernel_size,
        n_groups=config.n_groups,
        use_film_scale_modulation=config.use_film_scale_modulation,
        gradient_checkpointing=config.gradient_checkpointing,
    )


class FlowMatchingPolicy(PreTrainedPolicy):
    """Flow Matching policy: conditional 1D U-Net velocity field over action chunks (t=1 noise, t=0 data)."""

    config_class = FlowMatchingConfig
    name = "flow_matching"

    def __init__(self, config: FlowMatchingConfig, **kwargs):
        """``kwargs`` (dataset_stats, dataset_meta from LeRobot's factory): only checked (finite statistics);
        normalization lives in the processors."""
        super().__init__(config)
        config.validate_features()
        checks.check_dataset_stats(kwargs.get("dataset_meta"), self.name)
        self.config = config
        self.image_keys: list[str] = list(config.image_features)
        self.use_env_state = bool(config.use_env_state and config.env_state_feature is not None)

        state_dim = config.robot_state_feature.shape[0]
        self._viz_dim = 0
        if self.image_keys:
            n_enc = len(self.image_keys) if config.use_separate_rgb_encoder_per_camera else 1
            self.rgb_encoder = nn.ModuleList([make_rgb_encoder(config) for _ in range(n_enc)])
            self._viz_dim = self.rgb_encoder[0].feature_dim * len(self.image_keys)
        env_dim = config.env_state_feature.shape[0] if self.use_env_state else 0
        self.cond_dim_per_step = state_dim + self._viz_dim + env_dim
        self.unet = DiffusionConditionalUnet1d(
            _unet_view(config), global_cond_dim=self.cond_dim_per_step * config.n_obs_steps
        )
        self._init_aux_head(config, kwargs.get("dataset_stats"))  # last: the other weights' init is unchanged
        self.ema = WeightsEMA(self._averaged(), config.ema_decay) if config.ema_decay > 0 else None
        self._queues: dict[str, deque] = {}
        self.reset()

    def _init_aux_head(self, config: FlowMatchingConfig, dataset_stats: dict | None) -> None:
        """The auxiliary head of ``aux_env_state_coef``: z_viz -> min-max normalized environment state. Made
        from a dataset, the environment state leaves the inputs (a training target only: deployment never
        needs it) and its min/max become buffers; from a checkpoint, the saved width, the buffers loaded."""
        self.aux_head = None
        if config.aux_env_state_coef > 0 and config.aux_env_state_dim == 0:
            env = config.env_state_feature
            if env is None or not self.image_keys:
                raise ValueError(
                    f"aux_env_state_coef={config.aux_env_state_coef} regresses {OBS_ENV_STATE!r} from the "
                    "visual latent: train on a camera dataset collected with --env.privileged_state=true, or "
                    "set --policy.aux_env_state_coef=0"
                )
            config.aux_env_state_dim = env.shape[0]
        if config.aux_env_state_dim == 0:
            return
        config.input_features.pop(OBS_ENV_STATE, None)
        stats, dim = (dataset_stats or {}).get(OBS_ENV_STATE, {}), config.aux_env_state_dim
        for name in ("min", "max"):  # zeros until a checkpoint's are loaded when no dataset is given
            value = torch.as_tensor(stats.get(name, torch.zeros(dim)), dtype=torch.float32)
            self.register_buffer(f"aux_{name}", value.reshape(dim))
        self.aux_head = nn.Linear(self._viz_dim, config.aux_env_state_dim)

    # ------------------------------------------------------------------ LeRobot API
    def get_optim_params(self):
        return [p for p in self.parameters() if p.requires_grad]  # not the EMA copies

    def update(self) -> None:
        """One EMA step of the sampling weights (``ema_decay > 0``); lerobot-train calls it every step."""
        if self.ema is not None:
            self.ema.update(self._averaged())

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config=None, **kwargs):
        """LeRobot's loader, after a one-line error if ``config`` gives a feature another shape. With
        ``ema_decay > 0`` on a checkpoint saved without an EMA, the EMA starts from the loaded weights."""
        checks.check_checkpoint_fits(pretrained_name_or_path, config)
        policy = super().from_pretrained(pretrained_name_or_path, config=config, **kwargs)
        if policy.ema is not None and config is not None and not has_saved_ema(pretrained_name_or_path):
            logging.info("flow_matching: %s has no EMA; it starts from the loaded weights",
                         pretrained_name_or_path)
            policy.ema = WeightsEMA(policy._averaged(), policy.config.ema_decay)  # not the initial weights
        return policy

    def reset(self) -> None:
        """Clear the observation and action queues; call on env reset."""
        self._queues = {
            OBS_STATE: deque(maxlen=self.config.n_obs_steps),
            ACTION: deque(maxlen=self.config.n_action_steps),
        }
        if self.image_keys:
            self._queues[OBS_IMAGES] = deque(maxlen=self.config.n_obs_steps)
        if self.use_env_state:
            self._queues[OBS_ENV_STATE] = deque(maxlen=self.config.n_obs_steps)

    @property
    def viz_dim(self) -> int:
        """Width of the per-frame visual latent z_viz (0 without cameras)."""
        return self._viz_dim

    def forward(
        self, batch: dict[str, Tensor], reduction: str = "mean", generator: torch.Generator | None = None
    ) -> tuple[Tensor, dict]:
        """Flow-matching loss on a training batch (state (B, T, D_s), images (B, T, C, H, W), action
        (B, horizon, A), action_is_pad (B, horizon)).

        ``reduction``: "mean" (scalar) or "none" (per sample, for LeRobot's sample weighting)."""
        if reduction not in ("mean", "none"):
            raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}.")
        for key in (OBS_STATE, ACTION):
            if key not in batch:
                raise ValueError(f"The training batch lacks {key!r}; the flow_matching policy needs it.")
        checks.check_finite_batch(batch, self.name)
        actions = batch[ACTION]  # (B, horizon, A)
        is_pad = batch.get(ACTION_IS_PAD)
        if is_pad is not None:
            actions = repeat_last_valid(actions, is_pad.bool())  # padded values never reach the network
        if actions.shape[1] != self.config.horizon:
            raise ValueError(
                f"action chunk has {actions.shape[1]} steps but horizon={self.config.horizon}; the dataset "
                "delta indices must come from this config."
            )
        z_viz = self.encode_observations(batch) if self.image_keys else None  # (B, T, viz_dim)
        global_cond = self._global_cond(batch, z_viz=z_viz)  # (B, n_obs_steps * cond_dim_per_step)
        bsz = actions.shape[0]
        noise = torch.randn(actions.shape, generator=generator, device=actions.device, dtype=actions.dtype)
        t = self._sample_time(bsz, actions.device, generator).to(actions.dtype)  # (B,)
        t_b = t[:, None, None]  # (B, 1, 1)
        x_t = t_b * noise + (1 - t_b) * actions  # linear path x_t = t n + (1 - t) a
        target = noise - actions  # u = dx_t/dt = n - a
        pred = self.velocity(x_t, t, global_cond)  # (B, horizon, A)
        err = F.mse_loss(pred, target, reduction="none")  # (B, horizon, A)
        if is_pad is not None:
            mask = (~is_pad.bool()).unsqueeze(-1).to(err.dtype)  # (B, horizon, 1)
        else:
            mask = torch.ones_like(err[..., :1])  # (B, horizon, 1)
        valid = mask.sum(dim=(1, 2)) * err.shape[-1]  # (B,)
        per_sample = (err * mask).sum(dim=(1, 2)) / valid.clamp_min(1)  # (B,)
        aux = self._aux_loss(batch, z_viz)  # (B,) or None
        coef = self.config.aux_env_state_coef
        if aux is not None:
            per_sample = per_sample + coef * aux
        checks.check_finite_loss(per_sample, batch, self.name)  # before backward: no NaN weights get saved
        if reduction == "none":
            return per_sample, {}
        fm_loss = (err * mask).sum() / valid.sum().clamp_min(1)
        if aux is None:
            return fm_loss, {"fm_loss": fm_loss.item()}
        return fm_loss + coef * aux.mean(), {"fm_loss": fm_loss.item(), "aux_loss": aux.mean().item()}

    def _aux_loss(self, batch: dict[str, Tensor], z_viz: Tensor | None) -> Tensor | None:
        """Per-sample squared error (B,) of the auxiliary head over the window's frames; None without it."""
        if self.aux_head is None or self.config.aux_env_state_coef == 0:
            return None
        if OBS_ENV_STATE not in batch:
            raise ValueError(
                f"aux_env_state_coef > 0 but the training batch lacks {OBS_ENV_STATE!r}: train on a dataset "
                "collected with --env.privileged_state=true, or set --policy.aux_env_state_coef=0"
            )
        target = batch[OBS_ENV_STATE]  # (B, T, D_e) or (B, D_e)
        if target.ndim == 2:
            target = target.unsqueeze(1)  # (B, 1, D_e)
        span = (self.aux_max - self.aux_min).clamp_min(1e-8)  # (D_e,)
        target = 2 * (target - self.aux_min) / span - 1  # to [-1, 1], LeRobot's MIN_MAX
        pred = self.aux_head(z_viz[:, -target.shape[1]:])  # (B, T, D_e)
        return (pred - target).pow(2).mean(dim=(1, 2))  # (B,)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """(B, n_action_steps, A) normalized actions from the current step. Uses the rollout queues when
        ``select_action`` filled them, else the batch (state (B, T, D_s) or (B, D_s))."""
        if any(len(self._queues[k]) > 0 for k in self._queues if k != ACTION):
            obs = {k: torch.stack(list(self._queues[k]), dim=1) for k in self._queues if k != ACTION}
        else:
            obs = batch
        chunks = self.sample_action_chunks(obs, num_samples=1, noise=noise)  # (B, 1, horizon, A)
        return chunks[:, 0, : self.config.n_action_steps]  # (B, n_action_steps, A)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """One action (B, A) per call; predicts a chunk every ``n_action_steps`` calls. Batch: one frame,
        state (B, D_s), images (B, C, H, W)."""
        obs = {OBS_STATE: batch[OBS_STATE]}
        if self.image_keys:
            obs[OBS_IMAGES] = self._stack_cameras(batch)  # (B, N, C, H, W)
        if self.use_env_state:
            obs[OBS_ENV_STATE] = batch[OBS_ENV_STATE]
        self._queues = populate_queues(self._queues, obs)
        if len(self._queues[ACTION]) == 0:
            actions = self.predict_action_chunk(obs, noise=noise)  # (B, n_action_steps, A)
            self._queues[ACTION].extend(actions.transpose(0, 1))  # n_action_steps x (B, A)
        return self._queues[ACTION].popleft()

    # ------------------------------------------------------------------ FlowMPC-facing API
    def encode_observations(self, batch: dict[str, Tensor]) -> Tensor:
        """Per-frame visual latent z_viz (B, T, viz_dim), zero-width without cameras.

        Images: per camera key (B, T, C, H, W) or (B, C, H, W), or stacked ``observation.images``
        (B, T, N, C, H, W); normalized like the training data.
        """
        state = batch[OBS_STATE]
        if not self.image_keys:
            bsz, steps = state.shape[0], (state.shape[1] if state.ndim == 3 else 1)
            return state.new_zeros(bsz, steps, 0)  # (B, T, 0)
        images = self._stack_cameras(batch)  # (B, T, N, C, H, W)
        if images.ndim == 5:
            images = images.unsqueeze(1)  # (B, N, C, H, W) -> (B, 1, N, C, H, W)
        bsz, steps, n_cam = images.shape[:3]
        flat = images.flatten(0, 1)  # (B*T, N, C, H, W)
        encoders = self._net("rgb_encoder")
        if self.config.use_separate_rgb_encoder_per_camera:
            feats = [enc(flat[:, i]) for i, enc in enumerate(encoders)]  # N x (B*T, F)
            z = torch.cat(feats, dim=-1)  # (B*T, N*F)
        else:
            z = encoders[0](flat.flatten(0, 1))  # (B*T*N, F)
            z = z.reshape(bsz * steps, -1)  # (B*T, N*F)
        return z.reshape(bsz, steps, -1)  # (B, T, viz_dim)

    @torch.no_grad()
    def sample_action_chunks(
        self,
        batch: dict[str, Tensor],
        num_samples: int,
        generator: torch.Generator | None = None,
        z_viz: Tensor | None = None,
        noise: Tensor | None = None,
    ) -> Tensor:
        """Sample (B, num_samples, horizon, A) normalized action chunks starting at the current step.

        The observation is encoded once (or ``z_viz`` (B, T, viz_dim) is used) and shared by all samples and
        Euler steps: each Euler step is one U-Net call on B * num_samples chunks. ``T`` may be 1 or
        n_obs_steps (a single frame is repeated, as at the start of an episode). ``generator`` (on the
        policy's device) draws the initial noise unless ``noise`` (B * num_samples, horizon, A) is given.
        """
        if num_samples < 1:
            raise ValueError(f"num_samples must be >= 1, got {num_samples}.")
        global_cond = self._global_cond(batch, z_viz=z_viz)  # (B, G)
        bsz = global_cond.shape[0]
        cond = global_cond.repeat_interleave(num_samples, dim=0)  # (B*S, G), rows b*S .. b*S+S-1 = batch b
        shape = (bsz * num_samples, self.config.horizon, self.config.action_feature.shape[0])
        if noise is None:
            noise = torch.randn(
                shape, generator=generator, device=cond.device, dtype=get_dtype_from_parameters(self)
            )
        elif tuple(noise.shape) != shape:
            raise ValueError(f"noise must have shape {shape}, got {tuple(noise.shape)}.")
        x0 = euler_integrate(
            lambda x_t, t: self.velocity(x_t, t, cond), noise, self.config.num_inference_steps
        )  # (B*S, horizon, A): Euler from t=1 (noise) to t=0 (actions)
        if self.config.clip_sample_range is not None:
            x0 = x0.clamp(-self.config.clip_sample_range, self.config.clip_sample_range)
        return x0.reshape(bsz, num_samples, *shape[1:])  # (B, S, horizon, A)

    # ------------------------------------------------------------------ internals
    def velocity(self, x_t: Tensor, t: Tensor, global_cond: Tensor) -> Tensor:
        """v_theta(x_t, t | obs): x_t (B, horizon, A), t (B,) in [0, 1], global_cond (B, G)."""
        return self._net("unet")(x_t, t * self.config.time_embed_scale, global_cond=global_cond)

    def _averaged(self) -> dict[str, nn.Module]:
        """The networks sampling runs through, averaged when ``ema_decay > 0`` (not the auxiliary head)."""
        return {"unet": self.unet, **({"rgb_encoder": self.rgb_encoder} if self.image_keys else {})}

    def _net(self, name: str) -> nn.Module:
        """Network ``name`` to run: its EMA in eval mode when the policy keeps one, else the trained one."""
        return self.ema[name] if self.ema is not None and not self.training else getattr(self, name)

    def _sample_time(self, bsz: int, device: torch.device, generator: torch.Generator | None) -> Tensor:
        cfg = self.config
        if cfg.time_sampling == "uniform":
            return torch.rand(bsz, generator=generator, device=device)  # t ~ U[0, 1)
        # Beta sampling has no generator argument in torch.distributions: it draws from the global RNG.
        return sample_time_beta(
            bsz, device, alpha=cfg.time_beta_alpha, beta=cfg.time_beta_beta,
            scale=cfg.time_beta_scale, offset=cfg.time_beta_offset,
        )

    def _stack_cameras(self, batch: dict[str, Tensor]) -> Tensor:
        """Stack per-camera images on a camera axis: (B, [T,] C, H, W) each -> (B, [T,] N, C, H, W)."""
        if OBS_IMAGES in batch and isinstance(batch[OBS_IMAGES], Tensor):
            return batch[OBS_IMAGES]
        missing = [k for k in self.image_keys if k not in batch]
        if missing:
            have = sorted(k for k in batch if k.startswith(OBS_IMAGES))
            raise ValueError(
                f"Observation lacks camera(s) {missing} the policy was trained with (it has {have}); run the "
                "env with the same cameras (obs_mode='rgb') or map names with --rename_map."
            )
        return torch.stack([batch[k] for k in self.image_keys], dim=-4)  # (B, [T,] N, C, H, W)

    def _global_cond(self, batch: dict[str, Tensor], z_viz: Tensor | None = None) -> Tensor:
        """Flattened conditioning (B, n_obs_steps * cond_dim_per_step) from state, z_viz and env state."""
        n_obs = self.config.n_obs_steps
        state = batch[OBS_STATE]
        if state.ndim == 2:
            state = state.unsqueeze(1)  # (B, D_s) -> (B, 1, D_s)
        feats = [fit_obs_steps(state, n_obs)]  # (B, n_obs, D_s)
        if self.image_keys:
            if z_viz is None:
                z_viz = self.encode_observations(batch)  # (B, T, viz_dim)
            if z_viz.shape[-1] != self._viz_dim:
                raise ValueError(f"z_viz has width {z_viz.shape[-1]}, expected viz_dim={self._viz_dim}.")
            feats.append(fit_obs_steps(z_viz, n_obs))  # (B, n_obs, viz_dim)
        if self.use_env_state:
            if OBS_ENV_STATE not in batch:
                raise ValueError(f"use_env_state=True but the observation lacks {OBS_ENV_STATE!r}.")
            env = batch[OBS_ENV_STATE]
            if env.ndim == 2:
                env = env.unsqueeze(1)  # (B, D_e) -> (B, 1, D_e)
            feats.append(fit_obs_steps(env, n_obs))  # (B, n_obs, D_e)
        return torch.cat(feats, dim=-1).flatten(start_dim=1)  # (B, n_obs * cond_dim_per_step)


__all__ = ["FlowMatchingPolicy"]
