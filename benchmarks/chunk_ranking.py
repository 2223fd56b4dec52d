"""Does a FlowMPC world model rank the FM policy's own chunks by the outcomes they lead to? Measured with
branching rollouts in the simulator.

For each seed and branch step t (a chunk boundary of the FM), K CPU envs are reset to the same seed and kept
identical: until t the FM acts on env 0 and every env executes that action. At t the FM proposes K chunks
from env 0's observation (exactly what it samples one of there), the world model scores them with rerank's
J over their first n actions, and env k executes chunk k's first n_action_steps actions; then every env
runs the FM on its own to the end of the episode. Each chunk thus gets one real outcome (end success),
scored against its J:

- ``mixed``: branch points whose K outcomes are not all alike (only there can a ranking matter);
- ``AUC``: over the pairs (chunk that ended in success, chunk that failed) of one branch point, the chance
  that J ranks the success higher (0.5: chance, 1: perfect), pooled over the mixed branch points;
- ``FM``: the mean outcome of the K chunks, the FM policy's own success rate from that point;
  ``some chunk succeeds``: the share of points where one does (the most any ranking could reach);
  ``top-J``: the outcome of the chunk J ranks first (what `rerank` executes), averaged over branch points,
  and its gain over ``FM`` with a 95% normal interval over the points.

With ``--score_q`` (the default) the chunks are also ranked by the Q ensemble at their first action and the
branch state (Q_min(x, a_0) in the paper's value form), no model rollout (what ``--policy.rerank_score=q``
executes), and, for a checkpoint written by ``fit_chunk_preference.py``, by its chunk preference
(``--policy.rerank_score=preference``); they are always ranked by their consensus over the FM's executed
actions (the chunks' medoid first, no world model: ``--policy.rerank_score=consensus
--policy.rerank_horizon=0``); the table's ``score`` column says which ranking a row is about.

Its outcome after the branch is one FM rollout, so a chunk's outcome is a noisy label and a perfect ranker
would have AUC below 1; a ranker no better than chance has AUC 0.5 and ``top-J`` equal to ``FM`` up to noise.

    python benchmarks/chunk_ranking.py --output_dir=outputs/chunk_ranking \\
        --policy_path=outputs/bench_rgb/flowmpc_online/checkpoints/last/pretrained_model \\
        --env.obs_mode=rgb --env.camera_width=128 --env.camera_height=128 --seed=200000 --n_seeds=20

Runs over other seeds of the same checkpoint (e.g. one process each) are joined with
``--parts=[outputs/chunk_ranking_a,outputs/chunk_ranking_b]``. Each run also saves its branch points' model
states, chunks and outcomes (``branch_samples.safetensors``); ``--rescore=[<those folders>]`` scores the same
chunks with the world model of another ``--policy_path`` offline, in seconds and without the simulator, so a
new world model (or score) is measured on the same outcomes before any rollout.
"""

from __future__ import annotations

import json
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import Tensor
from tqdm import tqdm

from lerobot.envs import close_envs, make_env
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import OBS_STATE
from lerobot.utils.random_utils import set_seed

from lerobot_flowmpc import compat
from lerobot_flowmpc.atomic import atomic_dir
from lerobot_flowmpc.cli_config import parse_cli
from lerobot_flowmpc.envs.configuration_maniskill import ManiSkillEnvConfig
from lerobot_flowmpc.eval.metrics import auc, episodes_from_rollout
from lerobot_flowmpc.eval.rollouts import Variant, load_policy
from lerobot_flowmpc.paths import check_new_output_dir
from lerobot_flowmpc.policies.flowmpc.rerank import rank_proposals

SAMPLES = "branch_samples.safetensors"  # the points' x, chunks and outcomes, beside chunk_ranking.json


@dataclass
class ChunkRankingConfig:
    # The FlowMPC checkpoint whose world model scores the chunks (a pretrained_model folder).
    policy_path: str = ""
    # The env (CPU sim; the same --env.* flags as flowmpc-eval).
    env: EnvConfig = field(default_factory=ManiSkillEnvConfig)
    # First env seed (use validation seeds, not the held-out ones results are reported on).
    seed: int = 200_000
    # Seeds branched, seed .. seed + n_seeds - 1.
    n_seeds: int = 20
    # Episode steps at which the rollouts branch (multiples of the FM's n_action_steps).
    branch_steps: list[int] = field(default_factory=lambda: [0, 8, 16, 24])
    # K, chunks proposed at each branch point (one env each).
    num_chunks: int = 16
    # Actions of each chunk J scores, one ranking each (1: rerank's default, J = r_hat(x, a_0) + Q_min).
    score_lengths: list[int] = field(default_factory=lambda: [1, 4])
    # Also rank by the Q ensemble at each chunk's first action, no model rollout (rerank_score=q; score "q").
    score_q: bool = True
    # Where chunk_ranking.json and branch_samples.safetensors go (a new or empty folder); None: printed only.
    output_dir: Path | None = None
    # Output folders of earlier runs (other seeds of one checkpoint): print their joint table, run nothing.
    parts: list[Path] = field(default_factory=list)
    # Output folders of earlier runs whose saved chunks the world model of --policy_path scores again,
    # offline (no sim; prints the table, writes nothing): a new world model on the same outcomes.
    rescore: list[Path] = field(default_factory=list)

    @compat.reports_errors
    def __post_init__(self) -> None:
        if not self.policy_path and not self.parts:
            raise ValueError("pass --policy_path=<FlowMPC checkpoint> (or --parts=[<earlier outputs>])")
        if self.n_seeds < 1 or self.num_chunks < 2:
            raise ValueError(f"n_seeds={self.n_seeds}, num_chunks={self.num_chunks}: need n_seeds >= 1 and "
                             "num_chunks >= 2; fix --n_seeds / --num_chunks")
        if self.rescore and (self.parts or self.output_dir is not None):
            raise ValueError("--rescore prints the table of the saved chunks and writes nothing: drop "
                             "--parts / --output_dir")
        if any(t < 0 for t in self.branch_steps) or any(n < 1 for n in self.score_lengths):
            raise ValueError(f"branch_steps {self.branch_steps} must be >= 0 and score_lengths "
                             f"{self.score_lengths} >= 1; fix --branch_steps / --score_lengths")


class BranchingFM(torch.nn.Module):
    """The policy of one branched rollout over K envs reset to one seed (see the module docstring).

    Takes and returns what a policy does in LeRobot's ``rollout`` (normalized observations of the K envs,
    normalized actions (K, A)). After the branch step, ``scores`` holds {n: J over n actions (K,)} (and
    {"q": the Q ensemble at a_0 (K,)} with ``score_q``, {"preference": (K,)} if the checkpoint has one,
    {"consensus": (K,)} always),
    ``spread`` the largest difference between the K envs' observations at the branch (0: identical) and
    ``sample`` the model state x (Dx,) and the K normalized chunks (K, Hf, A) the outcomes belong to."""

    def __init__(self, flowmpc, branch_step: int, score_lengths: list[int], generator: torch.Generator,
                 score_q: bool = True):
        super().__init__()
        self.flowmpc, self.fm = flowmpc, flowmpc.fm
        self.n_exec = self.fm.config.n_action_steps
        if branch_step % self.n_exec:
            raise ValueError(f"branch step {branch_step} is no chunk boundary of the FM (n_action_steps "
                             f"{self.n_exec}): fix --branch_steps")
        self.branch_step, self.score_lengths, self.generator = branch_step, score_lengths, generator
        self.score_q = score_q
        self.keys = [OBS_STATE, *flowmpc.image_keys]
        self.reset()

    def reset(self) -> None:
        self.t = 0
        self.history: deque = deque(maxlen=self.fm.config.n_obs_steps)
        self.queue: deque = deque()
        self.scores: dict[int | str, Tensor] = {}
        self.spread = float("nan")
        self.sample: dict[str, Tensor] = {}

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor]) -> Tensor:
        frame = {k: batch[k] for k in self.keys}  # state (K, Ds), images (K, C, H, W)
        if not self.history:
            self.history.extend([frame] * self.history.maxlen)  # an episode's first frame fills the history
        else:
            self.history.append(frame)
        if not self.queue:
            hist = {k: torch.stack([f[k] for f in self.history], 1) for k in self.keys}  # (K, n_obs, ...)
            k_envs = hist[OBS_STATE].shape[0]
            if self.t < self.branch_step:  # env 0's FM chunk, executed by all
                first = {k: v[:1] for k, v in hist.items()}  # (1, n_obs, ...)
                chunk = self.fm.sample_action_chunks(first, 1, generator=self.generator)[:, 0]  # (1, Hf, A)
                chunk = chunk.expand(k_envs, -1, -1)  # (K, Hf, A)
            elif self.t == self.branch_step:
                chunk = self._branch(hist)  # (K, Hf, A)
            else:
                chunk = self.fm.sample_action_chunks(hist, 1, generator=self.generator)[:, 0]  # (K, Hf, A)
            self.queue.extend(chunk[:, : self.n_exec].transpose(0, 1))  # n_exec x (K, A)
        self.t += 1
        return self.queue.popleft()

    def _branch(self, hist: dict[str, Tensor]) -> Tensor:
        """K FM chunks from env 0's history, scored by the world model; chunk k for env k: (K, Hf, A)."""
        k_envs = hist[OBS_STATE].shape[0]
        self.spread = max(float((v - v[:1]).abs().max()) for v in hist.values())
        first = {k: v[:1] for k, v in hist.items()}  # (1, n_obs, ...)
        proposals = self.fm.sample_action_chunks(first, k_envs, generator=self.generator)  # (1, K, Hf, A)
        x = self.flowmpc.model_states(first)[:, -1]  # (1, n_obs, Dx) -> (1, Dx): the planner's x = [s, z_viz]
        scores = score_chunks(self.flowmpc, x, proposals, self.score_lengths, self.score_q)
        self.scores = {k: v[0] for k, v in scores.items()}  # (K,) each
        self.sample = {"x": x[0], "proposals": proposals[0]}  # (Dx,), (K, Hf, A) normalized
        return proposals[0]  # (1, K, Hf, A) -> (K, Hf, A)


@torch.no_grad()
def score_chunks(flowmpc, x: Tensor, proposals: Tensor, score_lengths: list[int], score_q: bool
                 ) -> dict[int | str, Tensor]:
    """Each ranking of the chunks: {n: J over n actions, "q": the Q ensemble at (x, a_0), Q_min(x, a_0) in
    the paper's value form, "preference": the checkpoint's chunk preference if it has one, "consensus": how
    near each chunk's executed actions lie to the others'}: x (P, Dx), proposals (P, K, Hf, A) (any device)
    -> (P, K) each."""
    wm = flowmpc.world_model
    device = next(wm.parameters()).device
    x, proposals = x.to(device), proposals.to(device)
    scores = {n: rank_proposals(wm, x, proposals, flowmpc.rerank_config(n))[1] for n in score_lengths}
    if score_q:
        scores["q"] = rank_proposals(wm, x, proposals, flowmpc.rerank_config(), score="q")[1]
    if flowmpc.preference is not None:
        scores["preference"] = rank_proposals(wm, x, proposals, flowmpc.rerank_config(), score="preference",
                                              preference=flowmpc.preference)[1]
    executed = flowmpc.rerank_config(flowmpc.fm_config.n_action_steps)
    scores["consensus"] = rank_proposals(wm, x, proposals, executed, score="consensus")[1]
    return scores


def summarize(points: list[dict]) -> list[dict]:
    """One row per (score, branch step) and one per score over all steps (score: "n" for J over n actions,
    "q" for the Q ensemble at a_0, "preference", "consensus"; only scores every point has): branch points,
    mixed ones, the FM's mean outcome, the share of points where some chunk succeeds, the top chunk's outcome,
    its gain over the FM with a 95% normal interval over the points, and the pooled within-point AUC."""
    rows = []
    steps = sorted({p["t"] for p in points})
    shared = set.intersection(*(set(p["scores"]) for p in points))  # parts may have scored other rankings
    for n in sorted(shared, key=lambda k: (not k.isdigit(), k.zfill(4))):
        for t in [*steps, None]:
            sel = [p for p in points if t is None or p["t"] == t]
            mixed = [p for p in sel if 0 < sum(p["end"]) < len(p["end"])]
            pairs, above = 0, 0.0
            for p in mixed:
                end = np.asarray(p["end"], dtype=bool)
                n_pairs = int(end.sum() * (~end).sum())
                above += auc(np.asarray(p["scores"][n]), end) * n_pairs
                pairs += n_pairs
            fm = np.array([np.mean(p["end"]) for p in sel])  # (P,)
            top = np.array([p["end"][int(np.argmax(np.nan_to_num(p["scores"][n], nan=-np.inf)))]
                            for p in sel], dtype=float)  # (P,)
            gain = top - fm  # (P,)
            half = 1.96 * gain.std(ddof=1) / np.sqrt(len(gain)) if len(gain) > 1 else float("nan")
            rows.append({"t": "all" if t is None else t, "score": n, "points": len(sel), "mixed": len(mixed),
                         "fm": float(fm.mean()), "any": float(np.mean([any(p["end"]) for p in sel])),
                         "top": float(top.mean()), "gain": float(gain.mean()), "gain_ci": float(half),
                         "auc": above / pairs if pairs else float("nan")})
    return rows


def print_table(points: list[dict], source: str) -> list[dict]:
    """Print the summary of ``points`` as a markdown table under a line naming ``source``; returns it."""
    rows = summarize(points)
    seeds = sorted({p["seed"] for p in points})
    spreads = [p["spread"] for p in points if not np.isnan(p["spread"])]  # NaN: not recorded (rescored)
    print(f"{source}: {len(points[0]['end'])} FM chunks per branch point, {len(seeds)} seeds {seeds[0]}-"
          f"{seeds[-1]}; largest observation difference between the envs before they branch: "
          f"{f'{max(spreads):.2g}' if spreads else 'not recorded'}")
    print("score n: J over n actions; q: the Q ensemble at the chunk's first action, Q_min(x, a_0) in the "
          "paper's value form; preference: the checkpoint's fitted chunk preference (no world model); "
          "consensus: the chunks' medoid over the executed actions (no world model)")
    print("| score | branch step | points | mixed | FM (mean of the chunks) | some chunk succeeds | "
          "top chunk | top - FM [95% CI] | AUC within mixed points |")
    print("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        print(f"| {r['score']} | {r['t']} | {r['points']} | {r['mixed']} | {r['fm']:.3f} | {r['any']:.3f} | "
              f"{r['top']:.3f} | {r['gain']:+.3f} [{r['gain'] - r['gain_ci']:+.3f}, "
              f"{r['gain'] + r['gain_ci']:+.3f}] | {r['auc']:.2f} |")
    return rows


def load_parts(parts: list[Path]) -> list[dict]:
    """The branch points of earlier runs' ``chunk_ranking.json`` (one evaluation split over seeds)."""
    points, owner = [], {}
    for part in parts:
        path = Path(part) / "chunk_ranking.json"
        if not path.is_file():
            raise SystemExit(f"{path} not found: pass output folders of chunk_ranking.py runs to --parts")
        for p in json.loads(path.read_text())["points"]:
            claim(owner, p, part)
            points.append(p)
    return points


def claim(owner: dict, point: dict, part: Path) -> None:
    """Record that ``part`` holds ``point``; a branch point (seed, step) in another part is refused."""
    key = (point["seed"], point["t"])
    if key in owner:
        raise SystemExit(f"seed {key[0]} branch step {key[1]} is in both {owner[key]} and {part}: give runs "
                         "of other seeds")
    owner[key] = part


def load_flowmpc(cfg: ChunkRankingConfig) -> tuple:
    """The FlowMPC policy of ``cfg.policy_path`` and its processors (``load_policy``); others refused."""
    loaded = load_policy(Variant("FlowMPC", cfg.policy_path), cfg.env)
    if loaded[0].name != "flowmpc":
        raise SystemExit(f"{cfg.policy_path} is a {loaded[0].name} checkpoint: pass a FlowMPC one (its world "
                         "model scores the chunks)")
    return loaded


def rescore_points(cfg: ChunkRankingConfig) -> list[dict]:
    """The branch points saved in ``cfg.rescore``, their chunks scored by the world model of
    ``cfg.policy_path`` (the outcomes are the saved ones)."""
    flowmpc = load_flowmpc(cfg)[0]
    points, owner = [], {}
    for part in cfg.rescore:
        saved = load_saved(part, "--rescore")
        if saved["x"].shape[1] != flowmpc.x_dim:
            raise SystemExit(f"{part} holds model states of width {saved['x'].shape[1]}, the world model of "
                             f"{cfg.policy_path} takes {flowmpc.x_dim}: rescore with a FlowMPC checkpoint of "
                             "the same FM")
        scores = score_chunks(flowmpc, saved["x"], saved["proposals"], cfg.score_lengths, cfg.score_q)
        for point in saved_points(saved, scores):
            claim(owner, point, part)
            points.append(point)
    return points


def load_saved(part: Path, flag: str) -> dict[str, Tensor]:
    """The branch points an earlier run saved in ``part`` (x (P, Dx), proposals (P, K, Hf, A), end (P, K),
    seed (P,), t (P,)); a folder without them is refused naming ``flag``."""
    path = Path(part) / SAMPLES
    if not path.is_file():
        raise SystemExit(f"{path} not found: pass output folders of chunk_ranking.py runs that saved their "
                         f"chunks to {flag}")
    return load_file(path)


def saved_points(saved: dict[str, Tensor], scores: dict) -> list[dict]:
    """Saved branch points as this script's points, ranked by ``scores`` ({name: (P, K)})."""
    return [{"seed": int(saved["seed"][i]), "t": int(saved["t"][i]), "spread": float("nan"),
             "end": saved["end"][i].tolist(), "scores": {str(k): v[i].tolist() for k, v in scores.items()}}
            for i in range(len(saved["seed"]))]  # (K,) each


def branch_points(cfg: ChunkRankingConfig) -> tuple[list[dict], dict[str, Tensor]]:
    """Run the branched rollouts of every seed and branch step of ``cfg``: the points, and their tensors
    (x (P, Dx), proposals (P, K, Hf, A), end (P, K), seed (P,), t (P,)) for training or scoring offline."""
    flowmpc, pre, post, env_pre, env_post = load_flowmpc(cfg)
    envs = make_env(cfg.env, n_envs=cfg.num_chunks)
    vec_env = next(iter(next(iter(envs.values())).values()))
    points: list[dict] = []
    samples: list[dict[str, Tensor]] = []
    try:
        for seed in tqdm(range(cfg.seed, cfg.seed + cfg.n_seeds), desc="seeds"):
            for t in cfg.branch_steps:
                set_seed(seed)
                gen = torch.Generator().manual_seed(seed * 1000 + t)
                policy = BranchingFM(flowmpc, t, cfg.score_lengths, gen, cfg.score_q)
                data = compat.rollout(env=vec_env, policy=policy, env_preprocessor=env_pre,
                                      env_postprocessor=env_post, preprocessor=pre, postprocessor=post,
                                      seeds=[seed] * cfg.num_chunks)
                if not policy.scores:
                    raise SystemExit(f"branch step {t} is past the episode's end: lower --branch_steps")
                episodes = episodes_from_rollout(data, [seed] * cfg.num_chunks)
                points.append({"seed": seed, "t": t, "spread": policy.spread,
                               "end": [e.end for e in episodes], "anytime": [e.anytime for e in episodes],
                               "scores": {str(n): s.tolist() for n, s in policy.scores.items()}})
                samples.append({**policy.sample, "end": torch.tensor(points[-1]["end"], dtype=torch.bool),
                                "seed": torch.tensor(seed), "t": torch.tensor(t)})
    finally:
        close_envs(envs)
    return points, {k: torch.stack([s[k] for s in samples]).contiguous() for k in samples[0]}


def main(argv: list[str] | None = None) -> list[dict]:
    cfg = parse_cli(ChunkRankingConfig, argv)
    if cfg.parts:
        return print_table(load_parts(cfg.parts), ", ".join(str(p) for p in cfg.parts))
    if cfg.rescore:
        return print_table(rescore_points(cfg), f"{cfg.policy_path} on the chunks of "
                           f"{', '.join(str(p) for p in cfg.rescore)}")
    if cfg.env.sim_backend == "gpu":
        raise SystemExit("chunk_ranking keeps K CPU envs identical until they branch: pass "
                         "--env.sim_backend=cpu")
    if cfg.output_dir is not None:
        check_new_output_dir(cfg.output_dir)  # before the rollouts, not after them
    points, tensors = branch_points(cfg)
    rows = print_table(points, cfg.policy_path)
    if cfg.output_dir is not None:
        with atomic_dir(cfg.output_dir) as tmp:
            (tmp / "chunk_ranking.json").write_text(json.dumps({"config": str(cfg), "points": points,
                                                                "rows": rows}))
            save_file(tensors, tmp / SAMPLES)
    return rows


if __name__ == "__main__":
    main()
