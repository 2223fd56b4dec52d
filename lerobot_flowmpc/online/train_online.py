"""``flowmpc-train-online``: online world-model training with a replay preloaded from expert data.

Loop (TD-MPC2-style, with the paper's preloaded buffer): collect ``n_envs`` episodes with the policy's planner
(exploration on) through LeRobot's ``rollout``, append them to the replay, then run ``utd_ratio`` gradient
updates per collected transition with ``policy.forward`` (the same losses ``lerobot-train`` uses) on
batches mixing expert and online frames. Checkpoints are LeRobot-format (``pretrained_model/`` loadable by
``lerobot-eval``) plus ``training_state/`` with the optimizer, RNG, counters and the replay, written to a
temp folder and renamed, so a killed run resumes from the last complete checkpoint (``--resume=true``).

Example::

    flowmpc-train-online --policy.path=outputs/flowmpc/checkpoints/last/pretrained_model \\
        --dataset.repo_id=local/pickcube --dataset.root=data/pickcube \\
        --env.type=maniskill --env.obs_mode=state --online_steps=2000 --output_dir=outputs/online

Modules: ``config`` (the settings), ``setup`` (the dataset, policy, processors and optimizer of a run),
``checkpoint`` (checkpoints, the rollouts dataset), ``collect`` (collection helpers), ``evaluation``,
``curve``, ``replay``; here ``OnlineTrainer``, whose methods are the loop's steps.
"""


import logging
import time
from functools import partial
from pathlib import Path

import draccus
import numpy as np
import torch
from tqdm import tqdm

from lerobot.configs import parser
from lerobot.envs import close_envs, make_env
from lerobot.utils.constants import ACTION, CHECKPOINTS_DIR, LAST_CHECKPOINT_LINK, REWARD, SUCCESS
from lerobot.utils.random_utils import set_seed

from lerobot_flowmpc.compat import parse_failure, rollout
from lerobot_flowmpc.online.checkpoint import (
    load_online_checkpoint,
    prepare_run_dir,
    save_online_checkpoint,
    write_rollouts_dataset,
)
from lerobot_flowmpc.online.collect import (
    NoisyPostprocessor,
    episodes_from_collection,
    replay_keys,
)
from lerobot_flowmpc.online.config import OnlineTrainConfig, check_config_path
from lerobot_flowmpc.online.curve import SuccessCurve
from lerobot_flowmpc.online.evaluation import evaluate_planner
from lerobot_flowmpc.online.replay import replay_from_dataset
from lerobot_flowmpc.online.setup import build_optimizer, build_policy, check_policy_type, load_dataset
from lerobot_flowmpc.policies.flowmpc.latent_cache import FM_LATENT, encode_frames, latent_metadata


def _crossed(now: int, prev: int, freq: int) -> bool:
    """Whether a multiple of ``freq`` lies in (prev, now]."""
    return freq > 0 and now // freq > prev // freq


def _fmt_row(values: dict) -> str:
    return " | ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in values.items())


class OnlineTrainer:
    """One online training run, new or resumed from its last checkpoint; ``run()`` is the loop.

    Building it loads the dataset and policy, the optimizer and the replay (preloaded from the dataset, or
    the checkpoint's with the counters and random generators) and opens the collection envs.
    """

    def __init__(self, cfg: OnlineTrainConfig):
        self.cfg = cfg
        self.output_dir = Path(cfg.output_dir)
        last_ckpt = prepare_run_dir(cfg)
        check_policy_type(cfg)
        cfg.policy.push_to_hub = False if cfg.policy.repo_id is None else cfg.policy.push_to_hub
        set_seed(cfg.seed)
        torch.set_num_threads(max(1, torch.get_num_threads()))

        self.dataset = load_dataset(cfg)
        self.policy, self.preprocessor, self.postprocessor, self.env_pre, self.env_post = build_policy(
            cfg, self.dataset
        )
        # FlowMPC with a camera FM: the replay holds each frame's FM latent, encoded once, not its images.
        self.image_keys = (list(self.policy.config.image_features) if getattr(self.policy, "viz_dim", 0)
                           else [])
        self.encode = partial(encode_frames, self.policy.fm, self.preprocessor) if self.image_keys else None
        self.keys = replay_keys(self.policy.config, self.dataset.meta.features, latent=bool(self.image_keys))
        self.optimizer, self.scheduler, self.grad_clip = build_optimizer(cfg, self.policy)
        self.generators = {
            "sample": torch.Generator().manual_seed(cfg.seed),
            "noise": torch.Generator().manual_seed(cfg.seed + 1),
        }
        if getattr(self.policy, "generator", None) is not None:  # planning noise and FM proposals
            self.generators["planner"] = self.policy.generator
        self.counters = {"env_steps": 0, "updates": 0, "episodes": 0}
        if cfg.resume:
            self._resume(last_ckpt)
        else:
            self._preload()

        self.wandb_logger = None
        if cfg.wandb.enable:
            from lerobot.common.wandb_utils import WandBLogger

            self.wandb_logger = WandBLogger(cfg)

        self.deltas = dict(
            observation_delta_indices=self.policy.config.observation_delta_indices,
            action_delta_indices=self.policy.config.action_delta_indices,
            reward_delta_indices=self.policy.config.reward_delta_indices,
        )
        self.envs = make_env(cfg.env, n_envs=cfg.n_envs)
        self.vec_env = next(iter(next(iter(self.envs.values())).values()))
        self.eval_envs = None  # opened by the first evaluation
        noise = self.generators["noise"]
        self.noisy_post = NoisyPostprocessor(self.postprocessor, cfg.action_noise_std, noise)
        self.metrics: dict = {}  # mean losses of the last updates
        self.last_eval: dict | None = None
        config = self.policy.config
        meta = {"label": f"FlowMPC ({getattr(config, 'mode', config.type)})",
                "n_episodes": cfg.eval.n_episodes,
                "seeds": [cfg.eval.seed, cfg.eval.seed + cfg.eval.n_episodes - 1]}
        self.curve = SuccessCurve(self.output_dir, meta, cfg.resume, self.counters["env_steps"])

    # ---- set-up ------------------------------------------------------------------------------------
    def _resume(self, last_ckpt: Path) -> None:
        self.counters, self.optimizer, self.scheduler, self.replay = load_online_checkpoint(
            last_ckpt, self.optimizer, self.scheduler, self.generators
        )
        if FM_LATENT in self.keys and FM_LATENT not in self.replay.keys:  # a replay saved with images
            self.replay.encode_images(self.image_keys, self.encode)
        counters, replay = self.counters, self.replay
        print(
            f"Resumed from {last_ckpt.resolve()}: {counters['env_steps']} env steps, {counters['episodes']} "
            f"episodes, {counters['updates']} updates; replay {len(replay)} frames "
            f"({replay.n_expert_frames} expert + {replay.n_online_frames} online); optimizer, scheduler "
            "and RNG states restored",
            flush=True,
        )

    def _preload(self) -> None:
        self.replay = replay_from_dataset(self.dataset, self.keys, self.image_keys, self.encode)
        self.output_dir.mkdir(parents=True, exist_ok=True)
        print(f"Replay preloaded with {len(self.replay)} expert frames ({self.replay.n_expert_episodes} "
              f"episodes) from {self.dataset.repo_id}", flush=True)

    # ---- the loop's steps ----------------------------------------------------------------------------
    def gradient_updates(self, n: int) -> dict:
        """``n`` updates on replay batches; returns the mean loss and scalar infos."""
        cfg, policy = self.cfg, self.policy
        policy.train()
        sums: dict[str, float] = {}
        for _ in range(n):
            batch = self.replay.sample(
                cfg.batch_size, self.generators["sample"], expert_fraction=cfg.expert_fraction, **self.deltas
            )
            batch = self.preprocessor(batch)
            loss, info = policy.forward(batch)
            if not torch.isfinite(loss):
                n_done = self.counters["updates"]
                raise FloatingPointError(f"non-finite loss {loss.item()} at update {n_done}")
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if self.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(policy.get_optim_params(), self.grad_clip)
            self.optimizer.step()
            if self.scheduler is not None:
                self.scheduler.step()
            if hasattr(policy, "update"):
                policy.update()
            self.counters["updates"] += 1
            sums["loss"] = sums.get("loss", 0.0) + float(loss.item())
            for k, v in (info or {}).items():
                if isinstance(v, (int, float)) or (torch.is_tensor(v) and v.numel() == 1):
                    sums[k] = sums.get(k, 0.0) + float(v)
        return {k: v / max(1, n) for k, v in sums.items()}

    def evaluate(self, mode: str | None = None) -> dict:
        """Evaluate on the fixed eval seeds (FlowMPC: in ``mode`` when given, e.g. fm_only)."""
        cfg = self.cfg
        if self.eval_envs is None:
            self.eval_envs = make_env(cfg.env, n_envs=min(cfg.eval.batch_size, cfg.eval.n_episodes))
        ev = next(iter(next(iter(self.eval_envs.values())).values()))
        return evaluate_planner(self.policy, self.preprocessor, self.postprocessor, self.env_pre,
                                self.env_post, ev, cfg.eval.n_episodes, cfg.eval.seed, mode)

    def evaluate_fm_baseline(self) -> None:
        """The FM alone on the eval seeds, once per run (a planner's curve's reference line)."""
        cfg = self.cfg
        if (cfg.eval_freq >= 0 and cfg.eval.fm_baseline and self.curve.fm_level is None
                and getattr(self.policy.config, "mode", None) not in (None, "fm_only")):
            ev = self.evaluate(mode="fm_only")
            tqdm.write(_fmt_row({"FM alone on the eval seeds": "", "end": ev["eval_end_success"],
                                 "anytime": ev["eval_anytime_success"]}))
            self.curve.set_fm_level(ev)

    def warm_up(self) -> None:
        """``warmup_updates`` updates on the preloaded replay, before the first online episode of a run."""
        if self.counters["updates"] == 0 and self.cfg.warmup_updates > 0:
            tqdm.write(f"warm-up: {self.cfg.warmup_updates} updates on the preloaded replay")
            self.metrics = self.gradient_updates(self.cfg.warmup_updates)

    def collect(self) -> tuple[dict, list[dict[str, np.ndarray]]]:
        """One episode per env (seeds continue the run's), appended to the replay; returns the ``rollout``
        data and the new episodes."""
        policy = self.policy
        seeds = [self.cfg.seed + self.counters["episodes"] + i for i in range(self.vec_env.num_envs)]
        explore = getattr(policy, "explore", None)
        if explore is not None:
            policy.explore = self.cfg.explore
        policy.eval()
        with torch.no_grad():
            data = rollout(self.vec_env, policy, self.env_pre, self.env_post, self.preprocessor,
                           self.noisy_post, seeds=seeds, return_observations=True)
        new_eps = episodes_from_collection(data, self.keys, self.image_keys, self.encode)
        for ep in new_eps:
            self.replay.add_episode(ep)
        self.counters["env_steps"] += sum(len(ep[ACTION]) for ep in new_eps)
        self.counters["episodes"] += len(new_eps)
        return data, new_eps

    def evaluate_and_log(self) -> None:
        """A point of the success curve at the current env steps."""
        self.last_eval = self.evaluate()
        self.curve.add_point(self.counters["env_steps"], self.counters["updates"], self.last_eval)
        scalars = {k: v for k, v in self.last_eval.items() if not isinstance(v, list)}
        tqdm.write(_fmt_row({"eval @ env_steps": self.counters["env_steps"], **scalars}))
        if self.wandb_logger is not None:
            self.wandb_logger.log_dict(scalars, self.counters["updates"], mode="eval")

    def save(self) -> None:
        """checkpoints/<env_steps>/, then checkpoints/last pointing at it."""
        path = save_online_checkpoint(self.cfg, self.counters, self.policy, self.preprocessor,
                                      self.postprocessor, self.optimizer, self.scheduler, self.replay,
                                      self.generators)
        replay = self.replay
        tqdm.write(f"checkpoint {path} (replay {len(replay)} frames: {replay.n_expert_frames} expert + "
                   f"{replay.n_online_frames} online)")

    def step(self, bar: tqdm) -> None:
        """Collect, update (``utd_ratio`` per new transition), log, then evaluate and save when due."""
        cfg, counters = self.cfg, self.counters
        t0 = time.perf_counter()
        prev_steps = counters["env_steps"]
        data, new_eps = self.collect()
        n_new = counters["env_steps"] - prev_steps
        collect_s = time.perf_counter() - t0
        n_upd = int(cfg.utd_ratio * counters["env_steps"]) - int(cfg.utd_ratio * prev_steps)
        t1 = time.perf_counter()
        self.metrics = self.gradient_updates(n_upd) if n_upd > 0 else {}
        row = {
            "env_steps": counters["env_steps"], "updates": counters["updates"],
            "return": float(np.mean([ep[REWARD].sum() for ep in new_eps])),
            "success_once": float(np.mean([bool(data["success"][b].any()) for b in range(len(new_eps))])),
            "success_end": float(np.mean([SUCCESS in ep and bool(ep[SUCCESS][-1]) for ep in new_eps])),
            **self.metrics,
            "lr": float(self.optimizer.param_groups[0]["lr"]),
            "replay": len(self.replay), "collect_s": collect_s, "update_s": time.perf_counter() - t1,
        }
        tqdm.write(_fmt_row(row))
        if self.wandb_logger is not None:
            self.wandb_logger.log_dict(row, counters["updates"], mode="train")
        bar.update(min(n_new, cfg.online_steps - bar.n))
        done = counters["env_steps"] >= cfg.online_steps
        if _crossed(counters["env_steps"], prev_steps, cfg.eval_freq) or (done and cfg.eval_freq >= 0):
            self.evaluate_and_log()
        if _crossed(counters["env_steps"], prev_steps, cfg.save_freq) or done:
            self.save()

    def finish(self) -> None:
        """The final checkpoint (unless just saved) and, with ``save_rollouts``, the online episodes."""
        if not (self.output_dir / CHECKPOINTS_DIR / f"{self.counters['env_steps']:06d}").exists():
            self.save()
        if self.cfg.save_rollouts:
            latent_meta = None
            if self.image_keys:  # the rollouts dataset is a cached one: the latent, no images
                latent_meta = latent_metadata(self.policy.fm, self.policy.config.fm_policy_path)
            rollouts = write_rollouts_dataset(self.cfg, self.replay, self.dataset.meta, latent_meta)
            if rollouts is not None:
                tqdm.write(f"online rollouts written as a LeRobotDataset to {rollouts}")

    def close(self) -> None:
        """Close the collection and evaluation envs."""
        close_envs(self.envs)
        if self.eval_envs is not None:
            close_envs(self.eval_envs)

    def run(self) -> dict:
        """The loop: FM baseline and first curve point, warm-up, collect/update steps, final save."""
        cfg = self.cfg
        try:
            self.evaluate_fm_baseline()
            if cfg.eval_freq > 0 and not self.curve.points:  # the planner before any online data: first point
                self.curve.add_point(self.counters["env_steps"], self.counters["updates"], self.evaluate())
            self.warm_up()
            bar = tqdm(total=cfg.online_steps, initial=min(self.counters["env_steps"], cfg.online_steps),
                       desc="online env steps", unit="step")
            while self.counters["env_steps"] < cfg.online_steps:
                self.step(bar)
            bar.close()
            self.finish()
        finally:
            self.close()
        last = self.output_dir / CHECKPOINTS_DIR / LAST_CHECKPOINT_LINK
        return {"counters": dict(self.counters), "replay_frames": len(self.replay),
                "n_expert_frames": self.replay.n_expert_frames, "metrics": self.metrics,
                "eval": self.last_eval, "last_checkpoint": str(last.resolve())}


def train_online(cfg: OnlineTrainConfig) -> dict:
    """Run (or resume) online training; returns the final counters and last metrics."""
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    return OnlineTrainer(cfg).run()


@parser.wrap()
def _main(cfg: OnlineTrainConfig) -> dict:
    return train_online(cfg)


def main() -> None:
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    check_config_path(parser.parse_arg("config_path"))
    try:
        _main()
    except draccus.utils.DraccusException as e:  # a bad option: one line, not draccus's traceback
        raise parse_failure(e) from None


if __name__ == "__main__":
    main()
