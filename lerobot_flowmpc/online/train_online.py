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
"""


import json
import logging
import math
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import draccus
import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from lerobot.common.train_utils import load_training_state, save_training_state
from lerobot.configs import parser
from lerobot.configs.default import DatasetConfig, WandBConfig
from lerobot.configs.policies import PreTrainedConfig
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.envs import close_envs, make_env, make_env_pre_post_processors
from lerobot.envs.configs import EnvConfig
from lerobot.policies import make_policy, make_pre_post_processors
from lerobot.scripts.lerobot_eval import rollout
from lerobot.utils.constants import (
    ACTION,
    CHECKPOINTS_DIR,
    LAST_CHECKPOINT_LINK,
    OBS_PREFIX,
    PRETRAINED_MODEL_DIR,
    REWARD,
    TRAINING_STATE_DIR,
)
from lerobot.utils.random_utils import set_seed

import lerobot_flowmpc  # noqa: F401  (registers maniskill + policy types)
from lerobot_flowmpc.atomic import atomic_dir, atomic_symlink
from lerobot_flowmpc.datasets import ENV_META_FILE, check_env_matches
from lerobot_flowmpc.envs.configuration_maniskill import ManiSkillEnvConfig
from lerobot_flowmpc.eval.metrics import aggregate
from lerobot_flowmpc.eval.rollouts import evaluate_policy
from lerobot_flowmpc.online.curve import CURVE_JSON, write_curve
from lerobot_flowmpc.online.replay import IMAGE_PREFIX, ReplayBuffer, replay_from_dataset

DONE = "next.done"
SUCCESS = "next.success"
ONLINE_STATE = "online_state.json"
GENERATOR_STATE = "online_generators.safetensors"
CONFIG_NAME = "online_train_config.json"


@dataclass
class OnlineTrainConfig:
    """Online training run (draccus; ``--policy.path`` or ``--policy.type`` like ``lerobot-train``).

    ``--config_path=<file>.json`` reads these fields from JSON (see configs/); flags beside it override it.
    """

    # Expert LeRobotDataset whose transitions preload the replay (Hub id and/or local root).
    dataset: DatasetConfig
    # Environment collected in (must produce the dataset's features).
    env: EnvConfig = field(default_factory=ManiSkillEnvConfig)
    # Policy to train: a FlowMPC checkpoint (--policy.path) or a fresh config (--policy.type=flowmpc ...).
    policy: PreTrainedConfig | None = None
    # Run folder: checkpoints/, online_rollouts/ (default outputs/train_online/<date>_<job_name>).
    output_dir: Path | None = None
    # Name of the run (logs, wandb).
    job_name: str | None = None
    # Continue from output_dir/checkpoints/last (policy, optimizer, counters, replay).
    resume: bool = False
    # Seed of torch/numpy and of the first collection episode (episode i of the run uses seed + i).
    seed: int = 1000
    # Total env transitions to collect (summed over envs); the run stops at the first episode end past it.
    online_steps: int = 1000
    # Parallel envs for collection.
    n_envs: int = 1
    # Gradient updates per collected transition.
    utd_ratio: float = 1.0
    # Gradient updates on the preloaded replay before the first online episode (0: none).
    warmup_updates: int = 0
    # Replay samples per gradient update.
    batch_size: int = 256
    # Share of each batch drawn from the expert frames (rest: online frames); null: uniform over all.
    expert_fraction: float | None = 0.5
    # Follow the policy's LR schedule over this run's updates (false: constant optimizer LR, as TD-MPC2).
    use_lr_schedule: bool = False
    # Let the planner explore during collection (policy.explore, e.g. FlowMPC's sampling noise).
    explore: bool = True
    # Std of extra Gaussian noise added to executed actions (env units, clipped to [-1, 1]); 0 disables.
    action_noise_std: float = 0.0
    # Evaluate every this many collected env steps (0: only at the end, -1: never).
    eval_freq: int = 0
    # Episodes per evaluation (seeds eval_seed, eval_seed + 1, ...).
    eval_n_episodes: int = 10
    # Parallel envs for evaluation.
    eval_batch_size: int = 1
    # First seed of evaluation episodes (disjoint from collection seeds by default).
    eval_seed: int = 100_000
    # Also evaluate the FM policy alone (mode fm_only) once on the same seeds: the curve's reference line.
    eval_fm_baseline: bool = True
    # Save a checkpoint every this many collected env steps (a final one is always saved).
    save_freq: int = 500
    # Also write the online episodes as a LeRobotDataset in output_dir/online_rollouts at the end.
    save_rollouts: bool = False
    # Weights & Biases logging (LeRobot's WandBLogger).
    wandb: WandBConfig = field(default_factory=WandBConfig)

    def __post_init__(self) -> None:
        policy_path = parser.get_path_arg("policy")
        if policy_path:
            # "policy": {"path": ..., <field>: ...} in a --config_path file, then --policy.<field> flags.
            overrides = parser.get_yaml_overrides("policy") + (parser.get_cli_overrides("policy") or [])
            self.policy = PreTrainedConfig.from_pretrained(policy_path, cli_overrides=overrides)
            self.policy.pretrained_path = Path(policy_path)
        for name in ("online_steps", "n_envs", "batch_size", "eval_n_episodes", "eval_batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.utd_ratio < 0:
            raise ValueError(f"utd_ratio must be >= 0, got {self.utd_ratio}")
        if self.expert_fraction is not None and not 0.0 <= self.expert_fraction <= 1.0:
            raise ValueError(f"expert_fraction must be in [0, 1] or null, got {self.expert_fraction}")
        if self.save_freq < 1:
            raise ValueError(f"save_freq must be >= 1, got {self.save_freq}")
        if not self.job_name:
            self.job_name = f"online_{self.policy.type if self.policy else 'policy'}"
        if self.output_dir is None:
            stamp = time.strftime(f"%Y-%m-%d/%H-%M-%S_{self.job_name}")
            self.output_dir = Path("outputs/train_online") / stamp

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        return ["policy"]

    # Attributes LeRobot's WandBLogger reads from a TrainPipelineConfig.
    @property
    def is_reward_model_training(self) -> bool:
        return False

    def to_dict(self) -> dict:
        return draccus.encode(self)


# ---- utilities -------------------------------------------------------------------------------------
def _replay_keys(policy_cfg: PreTrainedConfig, ds_features: dict) -> list[str]:
    keys = [k for k in policy_cfg.input_features if k.startswith(OBS_PREFIX)]
    keys += [ACTION, REWARD, DONE]
    if SUCCESS in ds_features:
        keys.append(SUCCESS)
    return keys


def _check_env_matches(policy_cfg: PreTrainedConfig, env_cfg: EnvConfig) -> None:
    fmap = env_cfg.features_map
    env_keys = {fmap[k]: ft for k, ft in env_cfg.features.items() if k in fmap}
    for key, ft in policy_cfg.input_features.items():
        if key not in env_keys:
            raise SystemExit(
                f"the env does not produce '{key}' that the policy needs (env gives {sorted(env_keys)}): "
                "set --env.obs_mode/--env.privileged_state to match the dataset the policy was trained on"
            )
        env_shape = tuple(env_keys[key].shape)
        if key.startswith(IMAGE_PREFIX):
            env_shape = (env_shape[2], env_shape[0], env_shape[1])  # env HWC -> policy CHW
        if env_shape != tuple(ft.shape):
            raise SystemExit(
                f"'{key}' has shape {env_shape} in the env but {tuple(ft.shape)} in the policy: match "
                "--env.camera_width/--env.camera_height/--env.obs_mode to the dataset"
            )


class _NoisyPostprocessor:
    """Postprocessor wrapper adding clipped Gaussian exploration noise (env units) with a seeded generator."""

    def __init__(self, post, std: float, generator: torch.Generator):
        self.post, self.std, self.generator = post, std, generator

    def __call__(self, action):
        action = self.post(action)
        if self.std > 0:
            noise = torch.randn(action.shape, generator=self.generator) * self.std  # (B, A)
            action = (action + noise.to(action.device, action.dtype)).clamp(-1.0, 1.0)
        return action


def episodes_from_collection(data: dict, keys: list[str]) -> list[dict[str, np.ndarray]]:
    """Split one ``rollout(return_observations=True)`` batch into per-env episodes in replay layout."""
    done = data["done"]  # (B, T)
    obs = data["observation"]  # {key: (B, T+1, ...)}
    episodes = []
    for b in range(done.shape[0]):
        t_end = int(done[b].int().argmax()) + 1 if bool(done[b].any()) else done.shape[1]
        ep: dict[str, np.ndarray] = {}
        for key in keys:
            if key.startswith(OBS_PREFIX):
                if key not in obs:
                    raise SystemExit(f"the env's observations lack '{key}'; got {sorted(obs)}")
                v = obs[key][b, :t_end]
                if key.startswith(IMAGE_PREFIX):
                    v = (v.movedim(-3, -1) * 255.0).round().clamp(0, 255).to(torch.uint8)  # (T, H, W, C)
                else:
                    v = v.float()
                ep[key] = v.numpy()
        ep[ACTION] = data[ACTION][b, :t_end].float().numpy()  # (T, A) executed env actions
        ep[REWARD] = data["reward"][b, :t_end].float().numpy()  # (T,)
        last = np.zeros(t_end, dtype=bool)
        last[-1] = True
        ep[DONE] = last
        if SUCCESS in keys:
            ep[SUCCESS] = data["success"][b, :t_end].bool().numpy()
        episodes.append(ep)
    return episodes


# ---- checkpoints ----------------------------------------------------------------------------------
def save_online_checkpoint(
    cfg: OnlineTrainConfig, counters: dict, policy, preprocessor, postprocessor, optimizer, scheduler,
    replay: ReplayBuffer, generators: dict[str, torch.Generator],
) -> Path:
    """Write checkpoints/<env_steps>/ via a temp folder + rename; point checkpoints/last at it."""
    root = Path(cfg.output_dir) / CHECKPOINTS_DIR
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"{counters['env_steps']:06d}"
    with atomic_dir(final, replace=True) as tmp:
        pretrained = tmp / PRETRAINED_MODEL_DIR
        policy.save_pretrained(pretrained)
        preprocessor.save_pretrained(pretrained)
        postprocessor.save_pretrained(pretrained)
        with open(pretrained / CONFIG_NAME, "w") as f:
            json.dump(cfg.to_dict(), f, indent=2, default=str)
        save_training_state(tmp, counters["updates"], optimizer, scheduler)
        state_dir = tmp / TRAINING_STATE_DIR
        replay.save(state_dir)
        save_file({k: g.get_state() for k, g in generators.items()}, str(state_dir / GENERATOR_STATE))
        (state_dir / ONLINE_STATE).write_text(json.dumps(counters, indent=2))
    atomic_symlink(final.name, root / LAST_CHECKPOINT_LINK)
    return final


def write_rollouts_dataset(cfg: OnlineTrainConfig, replay: ReplayBuffer, ds_meta) -> Path | None:
    """The online episodes of the replay as a LeRobotDataset at output_dir/online_rollouts (atomic)."""
    if replay.n_online_frames == 0:
        return None
    out = Path(cfg.output_dir) / "online_rollouts"
    features = {}
    for key in replay.keys:
        ft = dict(ds_meta.features[key])
        features[key] = {"dtype": ft["dtype"], "shape": tuple(ft["shape"]), "names": ft.get("names")}
    with atomic_dir(out, replace=True, create=False) as tmp:
        ds = LeRobotDataset.create(
            repo_id=f"{cfg.dataset.repo_id}_online", fps=ds_meta.fps, features=features,
            root=tmp, use_videos=any(ft["dtype"] == "video" for ft in features.values()),
        )
        task = getattr(cfg.env, "task_description", None) or str(cfg.env.task)
        for start, end in replay.episode_bounds[replay.n_expert_episodes:]:
            for i in range(start, end):
                frame = {"task": task}
                for key in replay.keys:
                    v = replay.column(key)[i]
                    frame[key] = v if key.startswith(IMAGE_PREFIX) or v.ndim else np.atleast_1d(v)
                    if features[key]["dtype"] == "float32":
                        frame[key] = np.asarray(frame[key], dtype=np.float32)
                ds.add_frame(frame)
            ds.save_episode()
        ds.finalize()
    return out


# ---- main loop ------------------------------------------------------------------------------------
def _crossed(now: int, prev: int, freq: int) -> bool:
    """Whether a multiple of ``freq`` lies in (prev, now]."""
    return freq > 0 and now // freq > prev // freq


def _fmt_row(values: dict) -> str:
    return " | ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in values.items())


def train_online(cfg: OnlineTrainConfig) -> dict:
    """Run (or resume) online training; returns the final counters and last metrics."""
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    output_dir = Path(cfg.output_dir)
    last_ckpt = output_dir / CHECKPOINTS_DIR / LAST_CHECKPOINT_LINK
    if cfg.resume:
        if not last_ckpt.is_dir():
            raise SystemExit(f"--resume=true but {last_ckpt} does not exist: start without --resume")
        for stale in (output_dir / CHECKPOINTS_DIR).glob(".*.tmp-*"):  # left by a kill during a save
            shutil.rmtree(stale, ignore_errors=True) if stale.is_dir() else stale.unlink()
        cfg.policy = PreTrainedConfig.from_pretrained(last_ckpt / PRETRAINED_MODEL_DIR)
        cfg.policy.pretrained_path = last_ckpt / PRETRAINED_MODEL_DIR
    elif last_ckpt.exists():
        raise SystemExit(f"{output_dir} already holds checkpoints: pass --resume=true or a new --output_dir")
    if cfg.policy is None:
        raise SystemExit("no policy: pass --policy.path=<FlowMPC checkpoint> or --policy.type=flowmpc ...")
    cfg.policy.push_to_hub = False if cfg.policy.repo_id is None else cfg.policy.push_to_hub
    set_seed(cfg.seed)
    torch.set_num_threads(max(1, torch.get_num_threads()))

    dataset = LeRobotDataset(cfg.dataset.repo_id, root=cfg.dataset.root, revision=cfg.dataset.revision)
    if isinstance(cfg.env, ManiSkillEnvConfig) and (Path(dataset.root) / ENV_META_FILE).is_file():
        try:  # the replay mixes expert and online frames: both must come from the same env settings
            check_env_matches(dataset.meta, cfg.env)
        except ValueError as e:
            raise SystemExit(f"--dataset and --env disagree: {e}") from None
    keys = _replay_keys(cfg.policy, dataset.meta.features)
    policy = make_policy(cfg=cfg.policy, ds_meta=dataset.meta)
    _check_env_matches(policy.config, cfg.env)
    device = str(policy.config.device)
    if cfg.policy.pretrained_path is not None:
        preprocessor, postprocessor = make_pre_post_processors(
            policy_cfg=cfg.policy, pretrained_path=str(cfg.policy.pretrained_path),
            preprocessor_overrides={"device_processor": {"device": device}},
        )
    else:
        preprocessor, postprocessor = make_pre_post_processors(
            policy_cfg=cfg.policy, dataset_stats=dataset.meta.stats
        )
    env_pre, env_post = make_env_pre_post_processors(env_cfg=cfg.env, policy_cfg=cfg.policy)

    total_updates = int(math.ceil(cfg.utd_ratio * cfg.online_steps)) + cfg.warmup_updates
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    sched_preset = policy.config.get_scheduler_preset()
    scheduler = None
    if cfg.use_lr_schedule and sched_preset is not None:
        scheduler = sched_preset.build(optimizer, max(1, total_updates))
    grad_clip = float(getattr(policy.config.get_optimizer_preset(), "grad_clip_norm", 0.0) or 0.0)
    generators = {
        "sample": torch.Generator().manual_seed(cfg.seed),
        "noise": torch.Generator().manual_seed(cfg.seed + 1),
    }
    counters = {"env_steps": 0, "updates": 0, "episodes": 0}

    if cfg.resume:
        state_dir = last_ckpt / TRAINING_STATE_DIR
        upd, optimizer, scheduler = load_training_state(last_ckpt, optimizer, scheduler)
        counters = json.loads((state_dir / ONLINE_STATE).read_text())
        if counters["updates"] != upd:
            raise SystemExit(
                f"checkpoint {last_ckpt.resolve()} is inconsistent: {upd} vs {counters['updates']} updates"
            )
        replay = ReplayBuffer.load(state_dir)
        for k, s in load_file(str(state_dir / GENERATOR_STATE)).items():
            generators[k].set_state(s)
        print(
            f"Resumed from {last_ckpt.resolve()}: {counters['env_steps']} env steps, {counters['episodes']} "
            f"episodes, {counters['updates']} updates; replay {len(replay)} frames "
            f"({replay.n_expert_frames} expert + {replay.n_online_frames} online); optimizer, scheduler "
            "and RNG states restored",
            flush=True,
        )
    else:
        replay = replay_from_dataset(dataset, keys)
        output_dir.mkdir(parents=True, exist_ok=True)
        print(f"Replay preloaded with {len(replay)} expert frames ({replay.n_expert_episodes} episodes) "
              f"from {dataset.repo_id}", flush=True)

    wandb_logger = None
    if cfg.wandb.enable:
        from lerobot.common.wandb_utils import WandBLogger

        wandb_logger = WandBLogger(cfg)

    deltas = dict(
        observation_delta_indices=policy.config.observation_delta_indices,
        action_delta_indices=policy.config.action_delta_indices,
        reward_delta_indices=policy.config.reward_delta_indices,
    )
    envs = make_env(cfg.env, n_envs=cfg.n_envs)
    vec_env = next(iter(next(iter(envs.values())).values()))
    eval_envs = None
    noisy_post = _NoisyPostprocessor(postprocessor, cfg.action_noise_std, generators["noise"])
    metrics: dict = {}
    last_eval: dict | None = None

    def do_updates(n: int) -> dict:
        policy.train()
        sums: dict[str, float] = {}
        for _ in range(n):
            batch = replay.sample(
                cfg.batch_size, generators["sample"], expert_fraction=cfg.expert_fraction, **deltas
            )
            batch = preprocessor(batch)
            loss, info = policy.forward(batch)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"non-finite loss {loss.item()} at update {counters['updates']}")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(policy.get_optim_params(), grad_clip)
            optimizer.step()
            if scheduler is not None:
                scheduler.step()
            if hasattr(policy, "update"):
                policy.update()
            counters["updates"] += 1
            sums["loss"] = sums.get("loss", 0.0) + float(loss.item())
            for k, v in (info or {}).items():
                if isinstance(v, (int, float)) or (torch.is_tensor(v) and v.numel() == 1):
                    sums[k] = sums.get(k, 0.0) + float(v)
        return {k: v / max(1, n) for k, v in sums.items()}

    def evaluate(mode: str | None = None) -> dict:
        """Evaluate on the fixed eval seeds (FlowMPC: in ``mode`` when given, e.g. fm_only)."""
        nonlocal eval_envs
        if eval_envs is None:
            eval_envs = make_env(cfg.env, n_envs=min(cfg.eval_batch_size, cfg.eval_n_episodes))
        ev = next(iter(next(iter(eval_envs.values())).values()))
        explore = getattr(policy, "explore", None)
        if explore is not None:
            policy.explore = False
        own_mode = policy.config.mode if mode is not None else None
        if mode is not None:
            policy.config.mode = mode
        policy.eval()
        try:
            eps = evaluate_policy(
                policy, preprocessor, postprocessor, env_pre, env_post, ev, cfg.eval_n_episodes, cfg.eval_seed
            )
        finally:
            if explore is not None:
                policy.explore = explore
            if own_mode is not None:
                policy.config.mode = own_mode
        agg = aggregate(eps)
        return {"eval_end_success": agg["end"]["rate"], "eval_anytime_success": agg["anytime"]["rate"],
                "eval_end_ci": [agg["end"]["ci_low"], agg["end"]["ci_high"]],
                "eval_anytime_ci": [agg["anytime"]["ci_low"], agg["anytime"]["ci_high"]],
                "eval_avg_return": agg["avg_sum_reward"], "eval_episodes": agg["n_episodes"]}

    def checkpoint() -> None:
        path = save_online_checkpoint(
            cfg, counters, policy, preprocessor, postprocessor, optimizer, scheduler, replay, generators
        )
        tqdm.write(f"checkpoint {path} (replay {len(replay)} frames: {replay.n_expert_frames} expert + "
                   f"{replay.n_online_frames} online)")

    curve_path = output_dir / CURVE_JSON
    curve = json.loads(curve_path.read_text()) if cfg.resume and curve_path.is_file() else {}
    curve_points: list[dict] = [p for p in curve.get("points", []) if p["env_steps"] <= counters["env_steps"]]
    fm_level: dict | None = curve.get("fm")
    curve_meta = {"label": f"FlowMPC ({getattr(policy.config, 'mode', policy.config.type)})",
                  "n_episodes": cfg.eval_n_episodes,
                  "seeds": [cfg.eval_seed, cfg.eval_seed + cfg.eval_n_episodes - 1]}

    def add_curve_point(ev: dict) -> None:
        curve_points.append({"env_steps": counters["env_steps"], "updates": counters["updates"],
                             "end": ev["eval_end_success"], "anytime": ev["eval_anytime_success"],
                             "end_ci": ev["eval_end_ci"], "anytime_ci": ev["eval_anytime_ci"]})
        write_curve(output_dir, curve_points, fm_level, curve_meta)

    try:
        if (cfg.eval_freq >= 0 and cfg.eval_fm_baseline and fm_level is None
                and getattr(policy.config, "mode", None) not in (None, "fm_only")):
            ev = evaluate(mode="fm_only")
            fm_level = {"end": ev["eval_end_success"], "anytime": ev["eval_anytime_success"],
                        "end_ci": ev["eval_end_ci"], "anytime_ci": ev["eval_anytime_ci"]}
            tqdm.write(_fmt_row({"FM alone on the eval seeds": "", "end": fm_level["end"],
                                 "anytime": fm_level["anytime"]}))
            write_curve(output_dir, curve_points, fm_level, curve_meta)
        if cfg.eval_freq > 0 and not curve_points:
            add_curve_point(evaluate())  # the planner before any online data: the curve's first point
        if counters["updates"] == 0 and cfg.warmup_updates > 0:
            tqdm.write(f"warm-up: {cfg.warmup_updates} updates on the preloaded replay")
            metrics = do_updates(cfg.warmup_updates)
        bar = tqdm(total=cfg.online_steps, initial=min(counters["env_steps"], cfg.online_steps),
                   desc="online env steps", unit="step")
        while counters["env_steps"] < cfg.online_steps:
            t0 = time.perf_counter()
            seeds = [cfg.seed + counters["episodes"] + i for i in range(vec_env.num_envs)]
            explore = getattr(policy, "explore", None)
            if explore is not None:
                policy.explore = cfg.explore
            policy.eval()
            with torch.no_grad():
                data = rollout(vec_env, policy, env_pre, env_post, preprocessor, noisy_post, seeds=seeds,
                               return_observations=True)
            new_eps = episodes_from_collection(data, keys)
            for ep in new_eps:
                replay.add_episode(ep)
            n_new = sum(len(ep[ACTION]) for ep in new_eps)
            prev_steps = counters["env_steps"]
            counters["env_steps"] += n_new
            counters["episodes"] += len(new_eps)
            collect_s = time.perf_counter() - t0
            n_upd = int(cfg.utd_ratio * counters["env_steps"]) - int(cfg.utd_ratio * prev_steps)
            t1 = time.perf_counter()
            metrics = do_updates(n_upd) if n_upd > 0 else {}
            row = {
                "env_steps": counters["env_steps"], "updates": counters["updates"],
                "return": float(np.mean([ep[REWARD].sum() for ep in new_eps])),
                "success_once": float(np.mean([bool(data["success"][b].any()) for b in range(len(new_eps))])),
                "success_end": float(np.mean([SUCCESS in ep and bool(ep[SUCCESS][-1]) for ep in new_eps])),
                **metrics,
                "lr": float(optimizer.param_groups[0]["lr"]),
                "replay": len(replay), "collect_s": collect_s, "update_s": time.perf_counter() - t1,
            }
            tqdm.write(_fmt_row(row))
            if wandb_logger is not None:
                wandb_logger.log_dict(row, counters["updates"], mode="train")
            bar.update(min(n_new, cfg.online_steps - bar.n))
            done = counters["env_steps"] >= cfg.online_steps
            if _crossed(counters["env_steps"], prev_steps, cfg.eval_freq) or (done and cfg.eval_freq >= 0):
                last_eval = evaluate()
                add_curve_point(last_eval)
                tqdm.write(_fmt_row({"eval @ env_steps": counters["env_steps"], **{
                    k: v for k, v in last_eval.items() if not isinstance(v, list)}}))
                if wandb_logger is not None:
                    wandb_logger.log_dict({k: v for k, v in last_eval.items() if not isinstance(v, list)},
                                          counters["updates"], mode="eval")
            if _crossed(counters["env_steps"], prev_steps, cfg.save_freq) or done:
                checkpoint()
        bar.close()
        if not (output_dir / CHECKPOINTS_DIR / f"{counters['env_steps']:06d}").exists():
            checkpoint()
        rollouts = write_rollouts_dataset(cfg, replay, dataset.meta) if cfg.save_rollouts else None
        if rollouts is not None:
            tqdm.write(f"online rollouts written as a LeRobotDataset to {rollouts}")
    finally:
        close_envs(envs)
        if eval_envs is not None:
            close_envs(eval_envs)
    return {"counters": dict(counters), "replay_frames": len(replay),
            "n_expert_frames": replay.n_expert_frames, "metrics": metrics, "eval": last_eval,
            "last_checkpoint": str((output_dir / CHECKPOINTS_DIR / LAST_CHECKPOINT_LINK).resolve())}


@parser.wrap()
def _main(cfg: OnlineTrainConfig) -> dict:
    return train_online(cfg)


def main() -> None:
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    check_config_path(parser.parse_arg("config_path"))
    _main()


def check_config_path(config_path: str | None) -> None:
    """One-line error for a ``--config_path`` that is missing or not valid JSON (before LeRobot parses it)."""
    if not config_path or not config_path.endswith(".json"):
        return
    try:
        json.loads(Path(config_path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SystemExit(
            f"cannot read --config_path={config_path} ({e}): pass a JSON file such as "
            "configs/online_pickcube_cpu.json"
        ) from e


if __name__ == "__main__":
    main()
