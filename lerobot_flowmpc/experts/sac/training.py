"""The SAC training loop: collect with the current policy, update, evaluate and checkpoint, resumably."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file
from tqdm import tqdm

from .buffer import TransitionBuffer
from .checkpoint import (
    META_FILE,
    TRAIN_STATE_FILE,
    _atomic_write_dir,
    build_agent,
    load_model_weights,
    read_checkpoint_meta,
    save_checkpoint,
)
from .config import IDENTITY_FIELDS, SACConfig, config_from_json, config_to_json
from .env import StateVecEnv
from .evaluation import evaluate


def _log(path: Path, record: dict[str, Any]) -> None:
    with path.open("a") as f:
        f.write(json.dumps(record) + "\n")


def train(cfg: SACConfig) -> dict[str, Any]:
    """Train SAC per `cfg`; returns the final counters and last evaluation. Writes into cfg.output_dir:
    `checkpoints/last` (and `checkpoints/<step>` at each evaluation) and `metrics.jsonl`."""
    out_dir = Path(cfg.output_dir)
    last_dir = out_dir / "checkpoints" / "last"
    if cfg.resume:
        if not (last_dir / META_FILE).is_file():
            raise FileNotFoundError(f"--resume given but {str(last_dir)!r} holds no checkpoint; drop --resume "
                                    "or point --output_dir at an earlier run")
        ckpt_dir, meta = read_checkpoint_meta(last_dir)
        saved = config_from_json(meta["config"])
        mismatched = [f"{k}: checkpoint {getattr(saved, k)!r} vs requested {getattr(cfg, k)!r}"
                      for k in IDENTITY_FIELDS if getattr(saved, k) != getattr(cfg, k)]
        if mismatched:
            raise ValueError("cannot resume with a different env/network (" + "; ".join(mismatched)
                             + "); use the checkpoint's settings or a new --output_dir")
    elif out_dir.exists() and (last_dir / META_FILE).is_file():
        raise FileExistsError(f"{str(out_dir)!r} already holds a SAC run; pass --resume=true to continue it "
                              "or choose another --output_dir")

    torch.set_num_threads(cfg.torch_threads)
    device = cfg.resolved_device()
    gen = torch.Generator(device=device)
    gen.manual_seed(cfg.seed)

    counters = {"env_steps": 0, "episodes": 0, "train_seconds": 0.0}
    start_step = 0
    env_seed = cfg.seed
    if cfg.resume:
        start_step = int(meta["counters"]["env_steps"])
        env_seed = cfg.seed + start_step  # fresh env seeds, not a replay of the first episodes
    envs = StateVecEnv(cfg.env_id, cfg.control_mode, cfg.reward_mode, cfg.sim_backend, cfg.num_envs, env_seed)
    eval_envs = StateVecEnv(cfg.env_id, cfg.control_mode, cfg.reward_mode, cfg.sim_backend,
                            min(cfg.num_envs, cfg.eval_episodes), cfg.seed + 1)
    env_info = {"env_id": cfg.env_id, "control_mode": cfg.control_mode, "obs_mode": "state",
                "reward_mode": cfg.reward_mode, "obs_dim": envs.obs_dim, "action_dim": envs.action_dim,
                "action_low": envs.action_low.tolist(), "action_high": envs.action_high.tolist(),
                "max_episode_steps": envs.max_episode_steps}
    agent = build_agent(cfg, env_info, device)
    buffer = TransitionBuffer(cfg.buffer_size, envs.obs_dim, envs.action_dim, device)
    if cfg.resume:
        if meta["env"]["obs_dim"] != envs.obs_dim or meta["env"]["action_dim"] != envs.action_dim:
            raise ValueError(f"checkpoint dims (obs {meta['env']['obs_dim']}, action {meta['env']['action_dim']})"
                             f" differ from the env's ({envs.obs_dim}, {envs.action_dim})")
        load_model_weights(agent, ckpt_dir)
        counters.update({k: meta["counters"][k] for k in counters})
        agent.num_updates = int(meta["counters"]["num_updates"])
        if (ckpt_dir / TRAIN_STATE_FILE).is_file():
            ts = load_file(str(ckpt_dir / TRAIN_STATE_FILE))
            agent.load_optimizer_tensors({k: v for k, v in ts.items() if k.endswith(
                ("exp_avg", "exp_avg_sq", "step")) and "_opt." in k})
            if "replay.obs" in ts:
                buffer.load_state_tensors(ts)
            if "generator_state" in ts and device.type == "cpu":
                gen.set_state(ts["generator_state"])
    out_dir.mkdir(parents=True, exist_ok=True)
    metrics_path = out_dir / "metrics.jsonl"
    _atomic_write_dir(out_dir / "config", lambda tmp: (tmp / "sac_config.json").write_text(
        json.dumps(config_to_json(cfg), indent=2)))

    eval_seeds = list(range(cfg.eval_seed, cfg.eval_seed + cfg.eval_episodes))
    last_eval: dict[str, Any] = {}

    def run_eval(step: int) -> dict[str, Any]:
        def policy(o: np.ndarray) -> np.ndarray:
            return agent.act(torch.as_tensor(o, device=device), deterministic=True).cpu().numpy()

        t0 = time.perf_counter()
        res = evaluate(policy, cfg.env_id, cfg.control_mode, eval_seeds, envs=eval_envs)
        rec = {"type": "eval", "env_steps": step, "episodes": len(eval_seeds),
               "success_once": float(res["success_once"].mean()),
               "success_at_end": float(res["success_at_end"].mean()),
               "return": float(res["return"].mean()), "eval_seconds": time.perf_counter() - t0,
               "train_seconds": counters["train_seconds"],
               "process_cpu_seconds": time.process_time()}  # CPU time of this invocation (shared machines)
        _log(metrics_path, rec)
        return rec

    def checkpoint(step: int, keep_copy: bool) -> None:
        counters["env_steps"] = step
        save_checkpoint(last_dir, agent, env_info, counters, buffer if cfg.save_replay_buffer else None, gen)
        if keep_copy:  # a light, model-only copy per evaluation step (no replay buffer)
            save_checkpoint(out_dir / "checkpoints" / f"{step:09d}", agent, env_info, counters, None, None)

    obs = envs.reset()
    step = start_step
    update_credit = 0.0
    ep_return = torch.zeros(cfg.num_envs)
    ep_success = torch.zeros(cfg.num_envs, dtype=torch.bool)
    recent: list[tuple[float, bool]] = []
    bar = tqdm(total=cfg.total_steps, initial=step, desc="sac", disable=not cfg.progress, mininterval=2.0)
    t_last = t_start = time.perf_counter()
    next_eval = (step // cfg.eval_every + 1) * cfg.eval_every if cfg.eval_every else None
    next_ckpt = (step // cfg.checkpoint_every + 1) * cfg.checkpoint_every if cfg.checkpoint_every else None
    info: dict[str, float] = {}
    try:
        while step < cfg.total_steps:
            if cfg.time_limit_s and time.perf_counter() - t_start > cfg.time_limit_s:
                bar.write(f"[sac] time limit {cfg.time_limit_s:.0f}s reached at step {step}")
                break
            if step < cfg.learning_starts:
                u = torch.rand((cfg.num_envs, envs.action_dim), generator=gen, device=device)
                low = torch.as_tensor(envs.action_low, device=device)
                high = torch.as_tensor(envs.action_high, device=device)
                action = low + u * (high - low)  # uniform over the action box, (N, A)
            else:
                action = agent.act(obs.to(device), deterministic=False, generator=gen)
            agent.obs_rms.update(obs.to(device))
            obs_next, true_next, reward, success, done = envs.step(action)
            # Time-limit ends are not terminal: always bootstrap (ManiSkill baseline's "always" mode).
            buffer.add(obs=obs, next_obs=true_next, action=action, reward=reward,
                       stop_bootstrap=torch.zeros_like(reward))
            ep_return += reward.cpu()
            ep_success |= success.cpu()
            for i in np.flatnonzero(done.cpu().numpy()):
                recent = (recent + [(float(ep_return[i]), bool(ep_success[i]))])[-20:]
                counters["episodes"] += 1
                ep_return[i] = 0.0
                ep_success[i] = False
            obs = obs_next
            step += cfg.num_envs
            bar.update(cfg.num_envs)

            if step >= cfg.learning_starts and buffer.size >= cfg.batch_size:
                update_credit += cfg.utd * cfg.num_envs
                while update_credit >= 1.0:
                    info = agent.update(buffer.sample(cfg.batch_size, gen), gen)
                    update_credit -= 1.0

            now = time.perf_counter()
            counters["train_seconds"] += now - t_last
            t_last = now
            if recent and step % (10 * cfg.num_envs) == 0:
                bar.set_postfix(train_succ=f"{np.mean([s for _, s in recent]):.2f}",
                                ret=f"{np.mean([r for r, _ in recent]):.1f}",
                                alpha=f"{info.get('alpha', float('nan')):.3f}",
                                eval_succ=f"{last_eval.get('success_once', float('nan')):.2f}", refresh=False)
            is_eval = next_eval is not None and step >= next_eval
            if is_eval:
                last_eval = run_eval(step)
                bar.write(f"[sac] step {step}: eval success_once {last_eval['success_once']:.2f} "
                          f"success_at_end {last_eval['success_at_end']:.2f} return {last_eval['return']:.1f} "
                          f"(train {counters['train_seconds']:.0f}s)")
                next_eval += cfg.eval_every
            if is_eval or (next_ckpt is not None and step >= next_ckpt):
                _log(metrics_path, {"type": "train", "env_steps": step, "episodes": counters["episodes"],
                                    "train_success_once": float(np.mean([s for _, s in recent])) if recent
                                    else None, **info})
                checkpoint(step, keep_copy=is_eval)
                while next_ckpt is not None and step >= next_ckpt:
                    next_ckpt += cfg.checkpoint_every
                t_last = time.perf_counter()  # evaluation and saving are not training time
        if not last_eval or last_eval["env_steps"] != step:
            last_eval = run_eval(step)
            bar.write(f"[sac] final step {step}: eval success_once {last_eval['success_once']:.2f} "
                      f"success_at_end {last_eval['success_at_end']:.2f}")
        checkpoint(step, keep_copy=True)
    finally:
        bar.close()
        envs.close()
        eval_envs.close()
    return {"env_steps": step, "episodes": counters["episodes"], "num_updates": agent.num_updates,
            "last_eval": last_eval}
