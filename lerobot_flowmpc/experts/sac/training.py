"""The SAC training loop: collect with the current policy, update, evaluate and checkpoint, resumably.

`train` writes into ``cfg.output_dir``: ``checkpoints/last`` (with optimizer state and replay buffer, so
``--resume`` continues exactly), a model-only ``checkpoints/<step>`` per evaluation, ``config/`` and
``metrics.jsonl`` (one json record per evaluation and per checkpoint).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file
from tqdm import tqdm

from lerobot_flowmpc.atomic import atomic_dir

from .agent import SACAgent
from .buffer import TransitionBuffer
from .checkpoint import (
    META_FILE,
    TRAIN_STATE_FILE,
    build_agent,
    load_model_weights,
    read_checkpoint_meta,
    save_checkpoint,
)
from .config import IDENTITY_FIELDS, SACConfig, config_field, config_from_json, config_to_json
from .env import StateVecEnv
from .evaluation import evaluate_expert

# Finished training episodes the progress bar and the train records average over.
RECENT_EPISODES = 20


@dataclass
class _Run:
    """What one `train` invocation works with."""

    cfg: SACConfig
    device: torch.device
    # Drives exploration noise, random warm-up actions and minibatch sampling.
    gen: torch.Generator
    envs: StateVecEnv
    eval_envs: StateVecEnv
    # Env dimensions and action bounds, stored in every checkpoint.
    env_info: dict[str, Any]
    agent: SACAgent
    buffer: TransitionBuffer
    # env_steps, episodes, train_seconds (saved with each checkpoint, restored on resume).
    counters: dict[str, Any]
    out_dir: Path


class _EpisodeStats:
    """Return and success of each env's running episode, and (return, success) of the last finished ones."""

    def __init__(self, num_envs: int):
        self.ep_return = torch.zeros(num_envs)
        self.ep_success = torch.zeros(num_envs, dtype=torch.bool)
        self.recent: list[tuple[float, bool]] = []

    def record(self, reward: torch.Tensor, success: torch.Tensor, done: torch.Tensor) -> int:
        """Add one step of all envs (each (N,)); returns how many episodes it finished."""
        self.ep_return += reward.cpu()
        self.ep_success |= success.cpu()
        finished = np.flatnonzero(done.cpu().numpy())
        for i in finished:
            self.recent = (self.recent + [(float(self.ep_return[i]), bool(self.ep_success[i]))])
            self.recent = self.recent[-RECENT_EPISODES:]
            self.ep_return[i] = 0.0
            self.ep_success[i] = False
        return len(finished)

    def success_rate(self) -> float:
        return float(np.mean([s for _, s in self.recent]))

    def mean_return(self) -> float:
        return float(np.mean([r for r, _ in self.recent]))


def _log(path: Path, record: dict[str, Any]) -> None:
    with path.open("a") as f:
        f.write(json.dumps(record) + "\n")


def _next_multiple(step: int, every: int) -> int | None:
    """The first multiple of `every` after `step` (None when `every` is 0: never)."""
    return (step // every + 1) * every if every else None


def _check_output_dir(cfg: SACConfig) -> tuple[Path, dict[str, Any]] | None:
    """Refuse to overwrite a run or to resume a missing/incompatible one; returns the checkpoint folder and
    its json when resuming."""
    out_dir = Path(cfg.output_dir)
    last_dir = out_dir / "checkpoints" / "last"
    if not cfg.resume:
        if out_dir.exists() and (last_dir / META_FILE).is_file():
            raise FileExistsError(f"{str(out_dir)!r} already holds a SAC run; pass --resume=true to continue "
                                  "it or choose another --output_dir")
        return None
    if not (last_dir / META_FILE).is_file():
        raise FileNotFoundError(f"--resume given but {str(last_dir)!r} holds no checkpoint; drop --resume "
                                "or point --output_dir at an earlier run")
    ckpt_dir, meta = read_checkpoint_meta(last_dir)
    saved = config_from_json(meta["config"])
    mismatched = [f"{k}: checkpoint {config_field(saved, k)!r} vs requested {config_field(cfg, k)!r}"
                  for k in IDENTITY_FIELDS if config_field(saved, k) != config_field(cfg, k)]
    if mismatched:
        raise ValueError("cannot resume with a different env/network (" + "; ".join(mismatched)
                         + "); use the checkpoint's settings or a new --output_dir")
    return ckpt_dir, meta


def _setup(cfg: SACConfig, resumed: tuple[Path, dict[str, Any]] | None) -> _Run:
    """Make the envs, agent and buffer (restored from the checkpoint when resuming); write config/."""
    torch.set_num_threads(cfg.torch_threads)
    device = cfg.resolved_device()
    gen = torch.Generator(device=device)
    gen.manual_seed(cfg.seed)
    counters = {"env_steps": 0, "episodes": 0, "train_seconds": 0.0}
    env_seed = cfg.seed
    if resumed is not None:  # fresh env seeds, not a replay of the first episodes
        env_seed = cfg.seed + int(resumed[1]["counters"]["env_steps"])
    e = cfg.env
    envs = StateVecEnv(e.task, e.control_mode, e.reward_mode, e.sim_backend, cfg.n_envs, env_seed)
    eval_envs = StateVecEnv(e.task, e.control_mode, e.reward_mode, e.sim_backend,
                            min(cfg.eval.batch_size, cfg.eval.n_episodes), cfg.seed + 1)
    env_info = {"env_id": e.task, "control_mode": e.control_mode, "obs_mode": "state",
                "reward_mode": e.reward_mode, "obs_dim": envs.obs_dim, "action_dim": envs.action_dim,
                "action_low": envs.action_low.tolist(), "action_high": envs.action_high.tolist(),
                "max_episode_steps": envs.max_episode_steps}
    agent = build_agent(cfg, env_info, device)
    buffer = TransitionBuffer(cfg.buffer_size, envs.obs_dim, envs.action_dim, device)
    run = _Run(cfg, device, gen, envs, eval_envs, env_info, agent, buffer, counters, Path(cfg.output_dir))
    if resumed is not None:
        _restore(run, *resumed)
    run.out_dir.mkdir(parents=True, exist_ok=True)
    with atomic_dir(run.out_dir / "config", replace=True) as tmp:
        (tmp / "sac_config.json").write_text(json.dumps(config_to_json(cfg), indent=2))
    return run


def _restore(run: _Run, ckpt_dir: Path, meta: dict[str, Any]) -> None:
    """Load weights, counters and (when saved) optimizer moments, replay contents and generator state."""
    envs, agent = run.envs, run.agent
    if meta["env"]["obs_dim"] != envs.obs_dim or meta["env"]["action_dim"] != envs.action_dim:
        raise ValueError(f"checkpoint dims (obs {meta['env']['obs_dim']}, action "
                         f"{meta['env']['action_dim']}) differ from the env's ({envs.obs_dim}, "
                         f"{envs.action_dim})")
    load_model_weights(agent, ckpt_dir)
    run.counters.update({k: meta["counters"][k] for k in run.counters})
    agent.num_updates = int(meta["counters"]["num_updates"])
    if not (ckpt_dir / TRAIN_STATE_FILE).is_file():
        return
    ts = load_file(str(ckpt_dir / TRAIN_STATE_FILE))
    agent.load_optimizer_tensors({k: v for k, v in ts.items() if k.endswith(
        ("exp_avg", "exp_avg_sq", "step")) and "_opt." in k})
    if "replay.obs" in ts:
        run.buffer.load_state_tensors(ts)
    if "generator_state" in ts and run.device.type == "cpu":
        run.gen.set_state(ts["generator_state"])


def _collect(run: _Run, obs: torch.Tensor, step: int, stats: _EpisodeStats) -> torch.Tensor:
    """Step every env once (uniform random actions before learning_starts, then the stochastic policy),
    store the transitions and return the next observations (N, D)."""
    cfg, envs, device = run.cfg, run.envs, run.device
    if step < cfg.learning_starts:
        u = torch.rand((cfg.n_envs, envs.action_dim), generator=run.gen, device=device)
        low = torch.as_tensor(envs.action_low, device=device)
        high = torch.as_tensor(envs.action_high, device=device)
        action = low + u * (high - low)  # uniform over the action box, (N, A)
    else:
        action = run.agent.act(obs.to(device), deterministic=False, generator=run.gen)
    run.agent.obs_rms.update(obs.to(device))
    obs_next, true_next, reward, success, done = envs.step(action)
    # Time-limit ends are not terminal: always bootstrap (ManiSkill baseline's "always" mode).
    run.buffer.add(obs=obs, next_obs=true_next, action=action, reward=reward,
                   stop_bootstrap=torch.zeros_like(reward))
    run.counters["episodes"] += stats.record(reward, success, done)
    return obs_next


def _learn(run: _Run, credit: float, info: dict[str, float]) -> tuple[float, dict[str, float]]:
    """One gradient update per whole unit of `credit`; returns the credit left and the last update's
    diagnostics (`info` unchanged when there was no update)."""
    while credit >= 1.0:
        info = run.agent.update(run.buffer.sample(run.cfg.batch_size, run.gen), run.gen)
        credit -= 1.0
    return credit, info


def _evaluate(run: _Run, step: int) -> dict[str, Any]:
    """Deterministic-policy episodes on the evaluation seeds; the record is also appended to metrics."""
    cfg, agent, device = run.cfg, run.agent, run.device
    seeds = list(range(cfg.eval.seed, cfg.eval.seed + cfg.eval.n_episodes))

    def policy(o: np.ndarray) -> np.ndarray:
        return agent.act(torch.as_tensor(o, device=device), deterministic=True).cpu().numpy()

    t0 = time.perf_counter()
    res = evaluate_expert(policy, cfg.env.task, cfg.env.control_mode, seeds, envs=run.eval_envs)
    rec = {"type": "eval", "env_steps": step, "episodes": len(seeds),
           "success_once": float(res["success_once"].mean()),
           "success_at_end": float(res["success_at_end"].mean()),
           "return": float(res["return"].mean()), "eval_seconds": time.perf_counter() - t0,
           "train_seconds": run.counters["train_seconds"],
           "process_cpu_seconds": time.process_time()}  # CPU time of this invocation (shared machines)
    _log(run.out_dir / "metrics.jsonl", rec)
    return rec


def _save(run: _Run, step: int, keep_copy: bool) -> None:
    """Write checkpoints/last (with replay buffer and generator when configured), plus a light, model-only
    checkpoints/<step> copy when `keep_copy`."""
    run.counters["env_steps"] = step
    ckpts = run.out_dir / "checkpoints"
    buffer = run.buffer if run.cfg.save_replay_buffer else None
    save_checkpoint(ckpts / "last", run.agent, run.env_info, run.counters, buffer, run.gen)
    if keep_copy:
        save_checkpoint(ckpts / f"{step:09d}", run.agent, run.env_info, run.counters, None, None)


def _eval_line(rec: dict[str, Any]) -> str:
    return f"eval success_once {rec['success_once']:.2f} success_at_end {rec['success_at_end']:.2f}"


def train(cfg: SACConfig) -> dict[str, Any]:
    """Train SAC per `cfg`; returns the final counters and last evaluation. Writes into cfg.output_dir:
    `checkpoints/last` (and `checkpoints/<step>` at each evaluation) and `metrics.jsonl`."""
    resumed = _check_output_dir(cfg)
    run = _setup(cfg, resumed)
    step = int(resumed[1]["counters"]["env_steps"]) if resumed is not None else 0
    last_eval: dict[str, Any] = {}
    obs = run.envs.reset()
    stats = _EpisodeStats(cfg.n_envs)
    update_credit, info = 0.0, {}
    bar = tqdm(total=cfg.total_steps, initial=step, desc="sac", disable=not cfg.progress, mininterval=2.0)
    t_last = t_start = time.perf_counter()
    next_eval = _next_multiple(step, cfg.eval_freq)
    next_ckpt = _next_multiple(step, cfg.save_freq)
    try:
        while step < cfg.total_steps:
            if cfg.time_limit_s and time.perf_counter() - t_start > cfg.time_limit_s:
                bar.write(f"[sac] time limit {cfg.time_limit_s:.0f}s reached at step {step}")
                break
            obs = _collect(run, obs, step, stats)
            step += cfg.n_envs
            bar.update(cfg.n_envs)
            if step >= cfg.learning_starts and run.buffer.size >= cfg.batch_size:
                update_credit, info = _learn(run, update_credit + cfg.utd_ratio * cfg.n_envs, info)

            now = time.perf_counter()
            run.counters["train_seconds"] += now - t_last
            t_last = now
            if stats.recent and step % (10 * cfg.n_envs) == 0:
                bar.set_postfix(train_succ=f"{stats.success_rate():.2f}", ret=f"{stats.mean_return():.1f}",
                                alpha=f"{info.get('alpha', float('nan')):.3f}",
                                eval_succ=f"{last_eval.get('success_once', float('nan')):.2f}", refresh=False)
            is_eval = next_eval is not None and step >= next_eval
            if is_eval:
                last_eval = _evaluate(run, step)
                bar.write(f"[sac] step {step}: {_eval_line(last_eval)} return {last_eval['return']:.1f} "
                          f"(train {run.counters['train_seconds']:.0f}s)")
                next_eval += cfg.eval_freq
            if is_eval or (next_ckpt is not None and step >= next_ckpt):
                _log(run.out_dir / "metrics.jsonl", {
                    "type": "train", "env_steps": step, "episodes": run.counters["episodes"],
                    "train_success_once": stats.success_rate() if stats.recent else None, **info})
                _save(run, step, keep_copy=is_eval)
                while next_ckpt is not None and step >= next_ckpt:
                    next_ckpt += cfg.save_freq
                t_last = time.perf_counter()  # evaluation and saving are not training time
        if not last_eval or last_eval["env_steps"] != step:
            last_eval = _evaluate(run, step)
            bar.write(f"[sac] final step {step}: {_eval_line(last_eval)}")
        _save(run, step, keep_copy=True)
    finally:
        bar.close()
        run.envs.close()
        run.eval_envs.close()
    return {"env_steps": step, "episodes": run.counters["episodes"], "num_updates": run.agent.num_updates,
            "last_eval": last_eval}
