"""``run_demo``: every stage of the FlowMPC pipeline into one new folder.

Stages (each prints its progress; heavy ones run LeRobot's own CLIs as subprocesses):

1. scripted privileged expert -> LeRobotDataset (``lerobot_flowmpc.datasets.collect``); with
   ``--expert=sac`` the paper's expert instead: a SAC agent on the privileged state trained first with
   ``SAC_RECIPE`` (``flowmpc-train-sac``, ``sac_steps`` env steps), or the one at ``--expert_path``;
2. Flow Matching policy: ``lerobot-train --policy.type=flow_matching``;
3. FlowMPC world model, offline: ``lerobot-train --policy.type=flowmpc --policy.fm_policy_path=<FM>``;
4. short online phase: ``flowmpc-train-online`` (replay preloaded with the demonstrations; collection
   in 10 parallel envs with the paper's planner and its exploration noise, interleaved with updates);
5. evaluation of FM alone and FlowMPC on the same env seeds (``flowmpc-eval``; also the online checkpoint
   in ``rerank`` mode by ``--rerank_rule``, see ``eval_variants``): anytime and end success
   with 95% Wilson intervals -> ``results.md``, ``results.json``, ``comparison.png`` in the output folder.

The default size targets about 20 minutes on a 2-core CPU with ``obs_mode=state`` (observation.state is
ManiSkill's flat state, which includes the cube pose; ``--obs_mode=rgb`` uses the camera and proprioception
as in the paper, at several times the cost). ``--size.type=toy`` runs every stage at a tiny size (pipeline
check; its numbers mean nothing).

The FlowMPC planner is the paper's (``flowmpc``: MPPI over the FM proposals plus Gaussian samples, first
action executed, replanned every step) with the constraint measured to keep it near the FM's support
(``PLANNER_FLAGS``); ``--flowmpc_mode=rerank`` lets the world model pick the best of the 24 FM chunks instead.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import sys
import time
from dataclasses import asdict
from pathlib import Path

from lerobot_flowmpc.demo.config import (
    EVAL_SEED,
    ONLINE_EVAL_SEED,
    ONLINE_SEED,
    POOL_Q_SIZE,
    DemoSize,
    rerank_row_rule,
)
from lerobot_flowmpc.demo.processes import evaluate_in_processes, run_stage
from lerobot_flowmpc.paths import check_new_output_dir

CKPT = Path("checkpoints") / "last" / "pretrained_model"


# The planner settings the demo trains its world model with (stored in the checkpoint's config): the paper's
# MPPI with residual samples around the FM chunks, a trust region around the FM's own chunk whose radius is
# the FM proposals' spread (at most 0.2), and a margin gate. Chosen on validation seeds (200000+, 300000+),
# never on the reported ones (100000+); see the README.
PLANNER_FLAGS = (
    "--policy.sampling_init=residual", "--policy.residual_std=0.05", "--policy.trust_radius=0.2",
    "--policy.trust_scale=1.0", "--policy.anchor_margin=0.5", "--policy.action_selection=best",
)
# The SAC expert's CPU recipe (2 envs, 256x256 MLPs, one update per env step, about 60 env steps/s on one
# core); its size-dependent flags come from _sac_cmd. CPU SAC runs are not reproducible here (the same command
# gave other losses after 5k steps) and learn PickCube after 55k-130k env steps, hence sac_steps = 150k.
SAC_RECIPE = (
    "--env.control_mode=pd_ee_delta_pos", "--n_envs=2", "--hidden_dims=[256,256]", "--batch_size=128",
    "--utd_ratio=1.0", "--buffer_size=500000", "--eval.n_episodes=10", "--eval.batch_size=2",
)
# The planner's control row (``control``): the FM's chunks executed through the planner, trust_radius = 0.
CONTROL_LABEL = "FM through the planner (trust_radius=0)"
# The rerank row's overrides per rerank rule (config.RERANK_RULES): j keeps the checkpoint's rerank settings
# (J over one action, all the FM's chunks); pool_q ranks the POOL_Q_SIZE most typical of them by
# Q_min(x, a_0) (chosen on validation seeds, docs/results.md, twenty-fifth run); its attribution row is the
# medoid alone, which reads no world model (paired against it in results.md).
RERANK_RULE_FLAGS = {
    "j": ("--mode=rerank",),
    "pool_q": ("--mode=rerank", "--rerank_score=q", f"--rerank_pool={POOL_Q_SIZE}", "--rerank_horizon=0"),
}
RERANK_LABELS = {"j": "FlowMPC rerank", "pool_q": f"FlowMPC rerank (Q among the medoid's {POOL_Q_SIZE})"}
MEDOID_FLAGS = ("--mode=rerank", "--rerank_score=consensus", "--rerank_horizon=0")
MEDOID_LABEL = "medoid of the FM's chunks (no world model)"


def cpu_seconds() -> float:
    """CPU time of this process plus its finished subprocesses (load-independent stage cost)."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _banner(i: int, n: int, title: str, t_start: float) -> None:
    print(f"\n=== [{i}/{n}] {title}  (elapsed {time.perf_counter() - t_start:.0f}s) ===", flush=True)


def _train_cmd(args: list[str], steps: int, batch: int, workers: int, seed: int, out: Path) -> list[str]:
    """``lerobot-train`` with the stage's own ``args`` and the flags every training stage shares."""
    return [sys.executable, "-m", "lerobot.scripts.lerobot_train", *args, f"--steps={steps}",
            f"--batch_size={batch}", f"--num_workers={workers}", f"--save_freq={steps}",
            f"--log_freq={max(1, steps // 20)}", "--wandb.enable=false", f"--seed={seed}",
            f"--output_dir={out}"]


def _sac_cmd(task: str, size: DemoSize, seed: int, out: Path) -> list[str]:
    """``flowmpc-train-sac`` with ``SAC_RECIPE``: random actions for the first 2000 steps (fewer at toy size),
    a 10-episode evaluation and a checkpoint every 5000."""
    every = min(5000, size.sac_steps)
    return [sys.executable, "-m", "lerobot_flowmpc.experts.sac.cli", f"--env.task={task}", *SAC_RECIPE,
            f"--total_steps={size.sac_steps}", f"--learning_starts={min(2000, size.sac_steps // 2)}",
            f"--eval_freq={every}", f"--save_freq={every}", "--progress=false", f"--seed={seed}",
            f"--output_dir={out}"]


def fm_policy_args(size: DemoSize, obs_mode: str) -> list[str]:
    """The FM's ``--policy.*`` flags of lerobot-train (the camera encoder's too for obs_mode=rgb)."""
    dims = ",".join(map(str, size.fm_down_dims))
    args = [
        "--policy.type=flow_matching", "--policy.device=cpu", "--policy.push_to_hub=false",
        f"--policy.horizon={size.fm_horizon}", f"--policy.n_action_steps={size.fm_n_action_steps}",
        f"--policy.down_dims=[{dims}]", "--policy.time_embed_dim=64",
        f"--policy.num_inference_steps={size.fm_inference_steps}",
        f"--policy.optimizer_lr={size.fm_lr}", f"--policy.scheduler_warmup_steps={min(100, size.fm_steps)}",
        f"--policy.ema_decay={size.fm_ema_decay}",
    ]
    return args + (fm_camera_args(size) if obs_mode == "rgb" else [])


def fm_camera_args(size: DemoSize) -> list[str]:
    """The FM's camera-encoder flags of lerobot-train for obs_mode=rgb."""
    crop = f"[{size.fm_crop},{size.fm_crop}]" if size.fm_crop else "null"
    resize = f"[{size.fm_resize},{size.fm_resize}]" if size.fm_resize else "null"
    return ["--policy.vision_backbone=small_conv", f"--policy.crop_shape={crop}",
            f"--policy.resize_shape={resize}",
            f"--policy.small_conv_channels=[{','.join(map(str, size.fm_conv_channels))}]",
            f"--policy.small_conv_pool={size.fm_pool}",
            f"--policy.small_conv_out_relu={str(size.fm_out_relu).lower()}",
            *([f"--policy.aux_env_state_coef={size.fm_aux_coef}"] if size.fm_aux_coef > 0 else [])]


def env_args(task: str, obs_mode: str, episode_length: int, camera_size: int) -> list[str]:
    """The ``--env.*`` flags of the pipeline's CPU-sim envs (the camera's size only for obs_mode=rgb)."""
    cam = [] if obs_mode == "state" else [f"--env.camera_width={camera_size}",
                                          f"--env.camera_height={camera_size}"]
    return ["--env.type=maniskill", f"--env.task={task}", f"--env.obs_mode={obs_mode}",
            f"--env.episode_length={episode_length}", "--env.sim_backend=cpu", "--env.render=false", *cam]


def write_results(output_dir: Path, results: dict[str, dict], env_cfg, n_episodes: int, first_seed: int,
                  baselines: list[str] | None = None, **extra) -> None:
    """The evaluation's files (``evaluate.write_outputs``: results.md pairing every policy with each of
    ``baselines``, results.json, comparison.png) into ``output_dir/eval`` and copies of them in
    ``output_dir``; the metadata names the env, the seeds ``first_seed``+, the 95% Wilson intervals and
    ``extra``."""
    from lerobot_flowmpc.eval import evaluate

    meta = {"env": evaluate.config_metadata(env_cfg), "n_episodes": n_episodes,
            "seeds": [first_seed, first_seed + n_episodes - 1], "confidence": 0.95, "interval": "wilson",
            **extra}
    evaluate.write_outputs(output_dir / "eval", results, None, meta, baselines)
    for name in ("results.md", "results.json", "comparison.png"):
        shutil.copy2(output_dir / "eval" / name, output_dir / name)


def eval_variants(fm: Path, online: Path, offline: Path, flowmpc_mode: str = "flowmpc",
                  rerank_row: str | None = "j", control: bool = False, ablations: bool = False) -> tuple:
    """The evaluation stage's policies: (rows on every seed, ablation rows on the first seeds).

    FM and FlowMPC always; the same online checkpoint also as the rerank row by the rule ``rerank_row``
    (``rerank_row_rule``'s answer; None: no row; ``pool_q`` adds the medoid alone after it), then, with
    ``flowmpc_mode="flowmpc"``, the control row."""
    from lerobot_flowmpc.eval.evaluate import Variant

    online, offline = str(online), str(offline)
    variants = [Variant("FM", str(fm)), Variant("FlowMPC", online)]
    if rerank_row is not None:  # the paper's planner and a reranker, one checkpoint
        variants.append(Variant(RERANK_LABELS[rerank_row], online, list(RERANK_RULE_FLAGS[rerank_row])))
        if rerank_row == "pool_q":  # its pool without the world model's choice within it
            variants.append(Variant(MEDOID_LABEL, online, list(MEDOID_FLAGS)))
    if flowmpc_mode == "flowmpc" and control:
        variants.append(Variant(CONTROL_LABEL, online, ["--trust_radius=0.0"]))
    ablation_variants = []
    if ablations:
        unconstrained = ["--trust_radius=null", "--trust_scale=null", "--anchor_margin=null"]
        ablation_variants = [
            Variant("mppi (no FM proposals)", online, ["--mode=mppi", *unconstrained]),
            Variant("no online data", offline),
            Variant("no constraint", online, unconstrained),
        ]
    return variants, ablation_variants


def run_demo(
    output_dir: Path,
    size: DemoSize,
    obs_mode: str = "state",
    seed: int = 0,
    quiet: bool = False,
    flowmpc_mode: str = "flowmpc",
    ablations: bool = False,
    rerank: bool = True,
    rerank_rule: str | None = None,
    control: bool = False,
    expert: str = "scripted",
    expert_path: Path | None = None,
    world_model: str = "state",
    horizon: int = 1,
    task: str = "PickCube-v1",
    eval_jobs: int = 0,
    reward_mode: str = "sparse",
    eval_seed: int = EVAL_SEED,
) -> dict:
    """Run all stages into ``output_dir`` (must be new); returns the evaluation results.

    With ``flowmpc_mode="flowmpc"`` and ``rerank`` the online checkpoint is also evaluated in ``rerank`` mode
    by ``rerank_rule`` (None: ``rerank_row_rule``'s choice by ``obs_mode``; ``pool_q`` adds the medoid alone);
    with ``control``, also with ``trust_radius=0``: every candidate clamped onto the FM's own chunk, so it
    executes the FM's chunks while drawing the planner's random numbers (the FM through the planner), and
    the planner's own effect is its paired difference to that row, without the FM's sampling noise.
    ``world_model`` / ``horizon``: the FlowMPC world model (``state`` with H = 1, the paper's PickCube choice,
    or ``latent``, TD-MPC2-style, with H = 3 for PickSingleYCB).
    ``ablations`` adds, on the first ``size.ablation_episodes`` of the same seeds: ``mppi`` (no FM proposals,
    no constraint), the offline checkpoint (no online data) and the online one without the trust region
    and gate (no constraint). ``expert="sac"`` collects the demonstrations with the SAC checkpoint at
    ``expert_path``, or trains one first (``SAC_RECIPE``, ``size.sac_steps`` env steps) into ``sac/``.
    ``eval_jobs``: ``flowmpc-eval`` processes at once, each policy's seeds split into that many ranges (0: one
    per CPU core; 1: one policy after the other in this process). ``reward_mode``: the demonstrations' and
    the online phase's ManiSkill reward, which the world model learns (``sparse``: binary, the paper's;
    ``normalized_dense``: ManiSkill's shaped reward in [0, 1]); the evaluation measures success either way.
    ``eval_seed``: the first evaluation seed (every policy on the ``size.eval_episodes`` seeds from it)."""
    import lerobot_flowmpc  # noqa: F401
    from lerobot_flowmpc.datasets.collect import collect_demos
    from lerobot_flowmpc.datasets.writing import quiet_writer_logs
    from lerobot_flowmpc.envs.configuration_maniskill import ManiSkillEnvConfig
    from lerobot_flowmpc.eval import evaluate

    rerank_rule = rerank_row_rule(rerank_rule, obs_mode, flowmpc_mode, rerank)  # None: no rerank row
    quiet_writer_logs()  # one progress bar for the collection, not one per saved episode
    output_dir = check_new_output_dir(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    logs = output_dir / "logs"
    logs.mkdir()
    t0 = time.perf_counter()
    stage_s: dict[str, float] = {}
    stage_cpu: dict[str, float] = {}
    cpu_mark = [cpu_seconds()]

    def stage_done(name: str, t_stage: float) -> None:
        stage_s[name] = time.perf_counter() - t_stage
        now = cpu_seconds()
        stage_cpu[name], cpu_mark[0] = now - cpu_mark[0], now
        print(f"[{name}] {stage_s[name]:.0f}s wall, {stage_cpu[name]:.0f} CPU-s", flush=True)
    train_sac = expert == "sac" and expert_path is None
    n, i = 5 + train_sac, 1 + train_sac
    py = sys.executable
    data_root, repo_id = output_dir / "data", f"local/flowmpc_demo_{task.split('-')[0].lower()}"

    if train_sac:
        _banner(1, n, f"SAC expert: flowmpc-train-sac ({size.sac_steps} env steps)", t0)
        t = time.perf_counter()
        expert_path = output_dir / "sac"
        run_stage(_sac_cmd(task, size, seed, expert_path), logs / "sac_train.log", quiet)
        stage_done("sac_train", t)
    _banner(i, n, f"{expert} expert -> LeRobotDataset ({size.episodes} episodes, obs_mode={obs_mode})", t0)
    t = time.perf_counter()
    env_cfg = ManiSkillEnvConfig(task=task, obs_mode=obs_mode, episode_length=size.episode_length,
                                 sim_backend="cpu", camera_width=size.camera_size,
                                 camera_height=size.camera_size, reward_mode=reward_mode,
                                 privileged_state=size.fm_aux_coef > 0)  # the FM's auxiliary target only
    res = collect_demos(env_cfg, data_root, size.episodes, repo_id=repo_id, expert=expert,
                        expert_path=expert_path, seed=seed, use_videos=size.video)
    print(f"{res.num_episodes} episodes, {res.num_frames} frames, expert end-success {res.success_rate:.0%}, "
          f"{res.seconds:.0f}s", flush=True)
    stage_done("collect", t)
    data_args = [f"--dataset.repo_id={repo_id}", f"--dataset.root={data_root}"]
    envs = env_args(task, obs_mode, size.episode_length, size.camera_size)

    _banner(i + 1, n, f"Flow Matching policy: lerobot-train ({size.fm_steps} steps)", t0)
    t = time.perf_counter()
    fm_dir = output_dir / "fm"
    fm_cmd = _train_cmd(fm_policy_args(size, obs_mode) + data_args, size.fm_steps, size.fm_batch,
                        size.num_workers, seed, fm_dir)
    run_stage(fm_cmd, logs / "fm_train.log", quiet)
    stage_done("fm_train", t)

    _banner(i + 2, n, f"FlowMPC world model, offline: lerobot-train ({size.wm_steps} steps)", t0)
    t = time.perf_counter()
    wm_dir = output_dir / "flowmpc_offline"
    planner = [
        f"--policy.num_samples={size.num_samples}", f"--policy.num_fm_samples={size.num_fm_samples}",
        f"--policy.iterations={size.iterations}", f"--policy.num_elites={size.num_elites}",
        f"--policy.mode={flowmpc_mode}", *(PLANNER_FLAGS if flowmpc_mode == "flowmpc" else ()),
    ]
    wm_policy = [
        "--policy.type=flowmpc", f"--policy.fm_policy_path={fm_dir / CKPT}",
        f"--policy.world_model={world_model}", f"--policy.horizon={horizon}",
        f"--policy.hidden_dim={size.wm_hidden}", f"--policy.num_q={size.num_q}", *planner,
        "--policy.device=cpu", "--policy.push_to_hub=false",
        f"--policy.scheduler_decay_steps={size.wm_steps}",
    ]
    run_stage(_train_cmd(wm_policy + data_args, size.wm_steps, size.wm_batch, size.num_workers, seed, wm_dir),
              logs / "flowmpc_offline_train.log", quiet)
    stage_done("flowmpc_offline_train", t)

    _banner(i + 3, n, f"FlowMPC online phase: flowmpc-train-online ({size.online_steps} env steps)", t0)
    t = time.perf_counter()
    online_dir = output_dir / "flowmpc_online"
    run_stage([py, "-m", "lerobot_flowmpc.online.train_online", f"--policy.path={wm_dir / CKPT}", *data_args,
               *envs, f"--env.reward_mode={reward_mode}",
               f"--online_steps={size.online_steps}",
               f"--warmup_updates={size.online_warmup}", f"--batch_size={size.online_batch}",
               f"--n_envs={size.online_envs}",
               f"--save_freq={size.online_steps}", f"--eval_freq={size.online_eval_freq}",
               f"--eval.n_episodes={size.online_eval_episodes}", f"--eval.batch_size={size.eval_batch}",
               f"--eval.seed={ONLINE_EVAL_SEED}", f"--seed={seed + ONLINE_SEED}",
               f"--output_dir={online_dir}"],
              logs / "flowmpc_online.log", quiet)
    stage_done("flowmpc_online", t)

    _banner(i + 4, n, f"evaluation: FM vs FlowMPC on the same {size.eval_episodes} seeds", t0)
    t = time.perf_counter()
    eval_dir = output_dir / "eval"
    variants, ablation_variants = eval_variants(
        fm_dir / CKPT, online_dir / CKPT, wm_dir / CKPT, flowmpc_mode=flowmpc_mode,
        rerank_row=rerank_rule, control=control, ablations=ablations)
    env_cfg = evaluate.parse_env_config(envs)
    n_abl = min(size.ablation_episodes, size.eval_episodes)
    workers = eval_jobs or os.cpu_count() or 1
    if workers > 1:
        groups = [(variants, size.eval_episodes), (ablation_variants, n_abl)]
        results = evaluate_in_processes(groups, envs, size.eval_batch, eval_seed,
                                        output_dir / "eval_parts", logs, workers)
    else:
        results = evaluate.evaluate_variants(variants, env_cfg, size.eval_episodes, size.eval_batch,
                                             eval_seed)
        if ablation_variants:
            results.update(evaluate.evaluate_variants(ablation_variants, env_cfg, n_abl, size.eval_batch,
                                                      eval_seed))
    # The control's and the medoid's own pairs beside the FM's (the planner's and pool_q's attribution).
    baselines = ["FM", *(b for b in (CONTROL_LABEL, MEDOID_LABEL) if b in results)]
    write_results(output_dir, results, env_cfg, size.eval_episodes, eval_seed, baselines)
    out = {"results": results, "output_dir": str(eval_dir)}
    stage_done("eval", t)
    if (online_dir / "curve.png").is_file():
        shutil.copy2(online_dir / "curve.png", output_dir / "curve.png")
    total = time.perf_counter() - t0
    summary = {"size": asdict(size), "task": task, "obs_mode": obs_mode, "seed": seed,
               "flowmpc_mode": flowmpc_mode, "reward_mode": reward_mode,
               "rerank_rule": rerank_rule,
               "world_model": world_model, "horizon": horizon, "eval_jobs": eval_jobs, "eval_seed": eval_seed,
               "expert": expert, "expert_path": None if expert_path is None else str(expert_path),
               "stage_seconds": stage_s,
               "stage_cpu_seconds": stage_cpu,
               "total_seconds": total, "cpu_count": os.cpu_count(),
               "results": {k: {m: v[m] for m in ("anytime", "end", "n_episodes")}
                           for k, v in out["results"].items()}}
    (output_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"\nDone in {total / 60:.1f} min ({sum(stage_cpu.values()) / 60:.1f} CPU-min). Stage times: "
          + ", ".join(f"{k} {v:.0f}s" for k, v in stage_s.items()))
    print(f"Results (end / anytime success, 95% Wilson CIs) in {output_dir}/results.md, "
          "plot comparison.png:\n")
    print((output_dir / "results.md").read_text())
    return out
