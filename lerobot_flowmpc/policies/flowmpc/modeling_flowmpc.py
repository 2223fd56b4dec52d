"""FlowMPC policy: a frozen FM policy proposes action chunks, a world model + MPPI refines them.

Model state (paper, "Overall Training Paradigm"): x_t = [s_t, z_viz,t] with s_t the FM-normalized
``observation.state`` and z_viz,t the frozen FM visual encoder's latent (absent for state-only FM policies).

``forward(batch)`` is the single home of the world-model losses (offline ``lerobot-train`` and online training
both call it). ``select_action`` plans one action per env step; the warm-start mean and the FM observation
history live in the policy and are cleared by ``reset()``. The FM policy is frozen (no gradients, eval mode)
and its weights and config are embedded in the FlowMPC checkpoint.
"""

from __future__ import annotations

from collections import deque
from dataclasses import replace
from typing import Any

import torch
from torch import Tensor

from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, DONE, OBS_STATE, REWARD

from .. import checks
from .configuration_flowmpc import FlowMPCConfig, fm_config_from_dict
from .latent_cache import FM_LATENT, check_latent_cache
from .planner import PlannerConfig, plan, plan_length
from .rerank import rank_proposals
from .world_model import LatentWorldModel, StateWorldModel, WorldModelLossWeights

COLLECT_HINT = (
    "record them with flowmpc-collect (it writes next.reward, next.done and next.success)"
)


def check_dataset_features(features: dict[str, Any]) -> None:
    """Raise a one-line ValueError when a dataset lacks what world-model training needs."""
    missing = [k for k in (REWARD, DONE, ACTION, OBS_STATE) if k not in features]
    if missing:
        raise ValueError(f"FlowMPC world-model training needs dataset features {missing}: {COLLECT_HINT}")


def _flow_matching_policy_class():
    try:
        from lerobot_flowmpc.policies.flow_matching.modeling_flow_matching import FlowMatchingPolicy
    except ImportError as e:  # pragma: no cover - only without the FM module
        raise ImportError(f"FlowMPC needs the flow_matching policy module: {e}") from e
    return FlowMatchingPolicy


class FlowMPCPolicy(PreTrainedPolicy):
    config_class = FlowMPCConfig
    name = "flowmpc"

    def __init__(
        self,
        config: FlowMPCConfig,
        dataset_stats: dict | None = None,
        dataset_meta: Any | None = None,
        _from_checkpoint: bool = False,
        **kwargs: Any,
    ):
        super().__init__(config)
        config.validate_features()
        if dataset_meta is not None:
            check_dataset_features(dataset_meta.features)
            checks.check_dataset_stats(dataset_meta, self.name)
            checks.check_reward_range(dataset_meta, self.name)
        fm_cls = _flow_matching_policy_class()
        fm_cfg = fm_config_from_dict(config.fm_config, device=config.device)
        if _from_checkpoint:
            self.fm = fm_cls(fm_cfg)  # weights are loaded from this checkpoint's model.safetensors
        elif config.fm_policy_path:
            self.fm = fm_cls.from_pretrained(config.fm_policy_path, config=fm_cfg)
        else:
            raise ValueError(
                "FlowMPCPolicy got an embedded fm_config but no weights: pass fm_policy_path or load a "
                "FlowMPC checkpoint with FlowMPCPolicy.from_pretrained"
            )
        self.fm.requires_grad_(False)
        self.fm.eval()
        self.fm_config = fm_cfg
        # a checkpoint's FM weights are loaded after __init__: from_pretrained checks
        if not _from_checkpoint:
            check_latent_cache(dataset_meta, self.fm, self.name)
        if fm_cfg.horizon < config.plan_length and config.effective_num_fm_samples > 0:
            raise ValueError(
                f"FM chunks have horizon {fm_cfg.horizon} < the {config.plan_length} planned actions "
                f"(horizon={config.horizon}, value_form={config.value_form!r}): lower --policy.horizon or "
                "use an FM policy with longer chunks"
            )

        self.state_dim = config.robot_state_feature.shape[0]
        self.viz_dim = int(self.fm.viz_dim)
        self.x_dim = self.state_dim + self.viz_dim
        action_ft = config.action_feature or fm_cfg.action_feature
        self.action_dim = action_ft.shape[0]
        self.register_buffer("preference", self._preference_weights(), persistent=False)  # (n, A) or None
        wm_kw = dict(
            num_q=config.num_q,
            gamma=config.gamma,
            tau=config.tau,
            rho=config.rho,
            loss_weights=WorldModelLossWeights(
                config.dynamics_coef, config.reward_coef, config.value_coef, config.bc_coef
            ),
        )
        if config.world_model == "state":
            self.world_model = StateWorldModel(
                self.x_dim, self.action_dim, config.hidden_dim, config.num_layers, **wm_kw
            )
        else:
            self.world_model = LatentWorldModel(
                self.x_dim,
                self.action_dim,
                config.hidden_dim,
                config.num_layers,
                latent_dim=config.latent_dim,
                simnorm_dim=config.simnorm_dim,
                **wm_kw,
            )
        self.image_keys = list(config.image_features)
        self.explore = False  # exploration noise on the executed action (online collection sets it)
        self._generator: torch.Generator | None = None
        self.reset()

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, strict: bool = True, **kwargs):
        """Load a FlowMPC checkpoint; the FM weights come from it, not from ``fm_policy_path``."""
        checks.check_checkpoint_fits(pretrained_name_or_path, kwargs.get("config"))
        kwargs["_from_checkpoint"] = True
        policy = super().from_pretrained(pretrained_name_or_path, strict=strict, **kwargs)
        check_latent_cache(kwargs.get("dataset_meta"), policy.fm, policy.name)
        return policy

    def _preference_weights(self) -> Tensor | None:
        """``config.rerank_preference`` as (n, A) weights (n at most the FM horizon), or None."""
        w = self.config.rerank_preference
        if not w:
            return None
        n = len(w) // self.action_dim
        if len(w) % self.action_dim or n > self.fm_config.horizon:
            raise ValueError(f"rerank_preference has {len(w)} weights: need n x {self.action_dim} (the "
                             f"action dim) with n <= {self.fm_config.horizon} (the FM horizon); fit them "
                             "again with benchmarks/fit_chunk_preference.py for this FM")
        return torch.tensor(w, dtype=torch.float32).view(n, self.action_dim)

    # ---- bookkeeping -------------------------------------------------------------------------
    def train(self, mode: bool = True):
        super().train(mode)
        self.fm.eval()  # the FM policy stays frozen in eval mode
        return self

    def get_optim_params(self) -> dict:
        return [p for p in self.world_model.parameters() if p.requires_grad]

    def update(self) -> None:
        """EMA of the world model's target networks (called by lerobot-train after each step)."""
        self.world_model.update()

    def reset(self) -> None:
        self._prev_mean: Tensor | None = None
        self._anchor: Tensor | None = None  # trust region: the anchor chunk (B, Hf, A) (anchor_choice)
        self._anchor_step = 0  # actions of the anchor chunk already executed
        self._queue: deque = deque()  # rerank mode: actions (B, A) of the chosen chunk still to execute
        self._chunks_ranked = 0  # chunks rerank chose (executed or anchored) since reset(), all envs together
        self._history: deque = deque(maxlen=self.fm_config.n_obs_steps)
        self.fm.reset()

    def seed(self, seed: int) -> None:
        """Reseed the generator used for planning noise and FM proposals."""
        self._get_generator().manual_seed(seed)

    @property
    def generator(self) -> torch.Generator:
        """The generator of planning noise and FM proposals (on the world model's device)."""
        return self._get_generator()

    def _get_generator(self) -> torch.Generator:
        device = next(self.world_model.parameters()).device
        if self._generator is None or self._generator.device != device:
            self._generator = torch.Generator(device=device).manual_seed(self.config.seed)
        return self._generator

    # ---- model states ------------------------------------------------------------------------
    @torch.no_grad()
    def encode_viz(self, frames: dict[str, Tensor]) -> Tensor | None:
        """Frozen FM visual latent of normalized frames (state (B, T, Ds), images (B, T, C, H, W))."""
        if self.viz_dim == 0:
            return None
        return self.fm.encode_observations(frames)  # (B, T, viz_dim)

    def model_states(self, batch: dict[str, Tensor]) -> Tensor:
        """x = [s, z_viz] for every frame of a batch: observation.state (B, T, Ds) -> (B, T, Dx). z_viz is
        the batch's cached observation.fm_latent (B, T, viz_dim) when it has one, else the encoded images."""
        cached = self.viz_dim > 0 and FM_LATENT in batch
        frames = {k: batch[k] for k in [OBS_STATE, *([FM_LATENT] if cached else self.image_keys)]}
        if frames[OBS_STATE].dim() == 2:
            frames = {k: v.unsqueeze(1) for k, v in frames.items()}  # (B, 1, ...)
        z_viz = frames[FM_LATENT] if cached else self.encode_viz(frames)  # (B, T, viz_dim) or None
        if cached and z_viz.shape[-1] != self.viz_dim:
            raise ValueError(
                f"{FM_LATENT} has width {z_viz.shape[-1]}, the FM's viz_dim is {self.viz_dim}: re-create the "
                "cache with python -m lerobot_flowmpc.datasets.latents and this FM checkpoint"
            )
        state = frames[OBS_STATE]
        x = state if z_viz is None else torch.cat([state, z_viz.to(state.dtype)], -1)  # (B, T, Dx)
        return self.clip_states(x)

    def clip_states(self, x: Tensor) -> Tensor:
        """Clip model states to [-state_clip, state_clip] (off-data states would dominate the MSE)."""
        c = self.config.state_clip
        return x if c <= 0 else x.clamp(-c, c)

    # ---- training ----------------------------------------------------------------------------
    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """World-model losses (paper, "Training Objectives") on a normalized batch of T-step slices:
        observation.* (B, T+1, ...), action (B, T, A), next.reward (B, T), next.done (B,) or (B, T)."""
        if reduction != "mean":
            raise ValueError(f"FlowMPCPolicy.forward supports reduction='mean' only, got {reduction!r}")
        missing = [k for k in (REWARD, DONE) if k not in batch]
        if missing:
            raise ValueError(f"FlowMPC world-model training needs {missing} in the batch: {COLLECT_HINT}")
        checks.check_finite_batch(batch, self.name)
        t = self.config.train_horizon
        b = batch[ACTION].shape[0]
        x = self.model_states(batch)  # (B, T+1, Dx)
        if x.shape[1] != t + 1:
            raise ValueError(
                f"FlowMPC ({self.config.world_model}) trains on {t}-step slices: observation.state needs "
                f"{t + 1} frames, got {x.shape[1]}; use the policy's delta indices"
            )
        action = batch[ACTION].reshape(b, t, self.action_dim)  # (B, T, A)
        reward = batch[REWARD].reshape(b, -1)[:, :t].to(x.dtype)  # (B, T)
        done_in = batch[DONE].reshape(b, -1).bool()  # (B, 1) or (B, T)
        done = torch.zeros(b, t, dtype=torch.bool, device=x.device)  # (B, T)
        if self.config.done_is_terminal:
            done[:, : done_in.shape[1]] = done_in[:, :t]

        def not_pad(key: str, sl: slice) -> Tensor:
            pad = batch.get(f"{key}_is_pad")
            return torch.ones(b, t, dtype=torch.bool, device=x.device) if pad is None else ~pad[:, sl]

        valid = not_pad(ACTION, slice(0, t)) & not_pad(REWARD, slice(0, t)) & not_pad(OBS_STATE, slice(0, t))
        next_valid = not_pad(OBS_STATE, slice(1, t + 1))  # (B, T): x_{t+1} is real data
        # Time-limit ends (the default): bootstrap through next.done; a transition whose x_{t+1} was not
        # stored (an episode's last frame) is left out of the Q loss instead of being treated as terminal.
        value_valid = valid if self.config.done_is_terminal else valid & next_valid
        loss, info = self.world_model.loss(x, action, reward, done, valid, next_valid, value_valid)
        checks.check_finite_loss(loss, batch, self.name)  # before backward: no NaN weights get saved
        return loss, info

    # ---- acting ------------------------------------------------------------------------------
    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """One planned action as a chunk of length 1: (B, 1, A) (advances the warm start)."""
        return self.select_action(batch).unsqueeze(1)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """Plan the next normalized action (B, A) from normalized observations (state (B, Ds), images)."""
        if self.config.mode == "fm_only":
            return self.fm.select_action(batch)
        checks.check_observation(batch, self.config.input_features, self.name)
        if self._history and self._history[-1][0][OBS_STATE].shape[0] != batch[OBS_STATE].shape[0]:
            self.reset()  # another number of envs without reset(): a new start (history, queue, anchor, mean)
        frame = {k: batch[k].unsqueeze(1) for k in [OBS_STATE, *self.image_keys]}  # (B, 1, ...)
        z_viz = self.encode_viz(frame)  # (B, 1, viz) or None
        if not self._history:
            self._history.extend([(frame, z_viz)] * self._history.maxlen)  # pad history with the first frame
        else:
            self._history.append((frame, z_viz))
        state = frame[OBS_STATE][:, 0]
        x = state if z_viz is None else torch.cat([state, z_viz[:, 0].to(state.dtype)], -1)  # (B, Dx)
        x = self.clip_states(x)

        gen = self._get_generator()
        if self.config.mode == "rerank" and self._queue:
            return self._explore_noise(self._queue.popleft(), gen)
        proposals = None
        k_pi = self.config.effective_num_fm_samples
        fm_draw = self.config.mode == "rerank" and 0 < self.config.rerank_chunks <= self._chunks_ranked
        if fm_draw:
            k_pi = 1  # past the chunks the world model chooses: the FM's own draw
        if k_pi > 0:
            hist = {k: torch.cat([f[k] for f, _ in self._history], 1) for k in frame}  # (B, n_obs, ...)
            hist_z = None if z_viz is None else torch.cat([z for _, z in self._history], 1)  # (B, n_obs, viz)
            proposals = self.fm.sample_action_chunks(
                hist, k_pi, generator=gen, z_viz=hist_z
            )  # (B, K_pi, Hf, A)
            if self.config.mode == "flowmpc" and self.config.has_anchor:
                proposals = self._with_anchor(x, proposals, gen)
        if self.config.mode == "rerank":
            if fm_draw:
                chunk = proposals[:, 0].clamp(-1.0, 1.0)  # (B, Hf, A), bounded as ranked chunks are
            else:
                chunk = self._rank(x, proposals, gen)  # (B, Hf, A)
                self._chunks_ranked += 1
            self._queue = deque(chunk[:, : self.fm_config.n_action_steps].transpose(0, 1))  # n_exec x (B, A)
            return self._explore_noise(self._queue.popleft(), gen)
        action, self._prev_mean = plan(
            self.world_model, x, proposals, self._prev_mean, self.config.planner_config(), gen, self.explore
        )
        return action

    def rerank_config(self, num_scored: int | None = None) -> PlannerConfig:
        """The planner config with which rerank mode scores FM chunks: J over their first ``num_scored``
        actions (default ``rerank_horizon``; 0 there: the FM's n_action_steps), at most the FM horizon."""
        n_scored = num_scored or self.config.rerank_horizon or self.fm_config.n_action_steps
        cfg = self.config.planner_config()
        extra = plan_length(cfg) - cfg.horizon  # 1 with the paper's J: H+1 actions for horizon H
        return replace(cfg, horizon=min(n_scored, self.fm_config.horizon) - extra)

    def _rank(self, x: Tensor, proposals: Tensor, gen: torch.Generator | None) -> Tensor:
        """The chunk rerank executes (or anchors on): x (B, Dx), proposals (B, K_pi, Hf, A) -> (B, Hf, A)."""
        c = self.config
        chunk, _ = rank_proposals(self.world_model, x, proposals, self.rerank_config(), c.rerank_top_k, gen,
                                  c.rerank_score, self.preference, c.rerank_pool)
        return chunk

    def _with_anchor(self, x: Tensor, proposals: Tensor, gen: torch.Generator | None) -> Tensor:
        """Put the FM policy's own plan first: its current chunk, advanced by the actions already executed and
        resampled (from the fresh proposals) every n_action_steps, as the FM executes its chunks (its first
        action is exactly the FM's; planned steps past the executed part use the rest of the same chunk).
        With anchor_choice="rerank" a fresh chunk is the one rerank mode would execute (x (B, Dx)); it then
        stands first and also keeps its own place among the proposals (the FM's first draw is left out)."""
        n_exec = self.fm_config.n_action_steps
        if self._anchor is None or self._anchor_step >= n_exec:
            self._anchor, self._anchor_step = proposals[:, 0], 0  # (B, Hf, A): a fresh FM chunk
            ranked = self.config.rerank_chunks == 0 or self._chunks_ranked < self.config.rerank_chunks
            if self.config.anchor_choice == "rerank" and ranked:
                self._anchor = self._rank(x, proposals, gen)  # (B, Hf, A)
                self._chunks_ranked += 1
        step = self._anchor_step
        rest = self._anchor[:, step:]  # (B, Hf - step, A)
        anchored = proposals.clone()
        anchored[:, 0] = torch.cat([rest, rest[:, -1:].expand(-1, step, -1)], 1)  # (B, Hf, A)
        self._anchor_step += 1
        return anchored

    def _explore_noise(self, action: Tensor, gen: torch.Generator) -> Tensor:
        """Rerank mode: N(0, explore_std^2) on the executed action while collecting online."""
        if not self.explore or self.config.explore_std == 0:
            return action
        noise = torch.randn(action.shape, generator=gen, device=action.device, dtype=action.dtype)
        return (action + self.config.explore_std * noise).clamp(-1.0, 1.0)
