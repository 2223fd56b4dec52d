"""Fine-tune a FlowMPC world model's Q heads on the branch points ``chunk_ranking.py`` saved, so that the
Q ensemble at a state and a chunk's first action, Q_i(x, a_0) (what ``--policy.rerank_score=q`` ranks by),
orders the FM's own chunks there by the outcomes they led to; write the result as a new checkpoint.

The loss, full batch over the branch points, Adam on the Q heads alone (everything else, their EMA targets
included, stays as it was):

    L = mean over heads h and pairs (i succeeded, j failed) of one point of
            softplus(Q_h(x, a_0^j) - Q_h(x, a_0^i))
        + anchor * mean (Q_h(x, a_0^k) - Q_h^before(x, a_0^k))^2

(a pairwise ranking loss, and a pull toward the values TD training gave Q on the same inputs). With two or
more ``--samples`` folders it first prints a leave-one-folder-out table (each folder's points scored by Q
fine-tuned on the other folders, ``chunk_ranking.py``'s columns; ``q`` is the fine-tuned Q, ``q before`` the
checkpoint's own), then fine-tunes on all of them and, with ``--output_dir``, writes the checkpoint:

    python benchmarks/finetune_q_on_branches.py --policy_path=<run>/checkpoints/last/pretrained_model \\
        --samples=[outputs/chunk_ranking_a,outputs/chunk_ranking_b] --output_dir=outputs/q_on_branches
    python benchmarks/chunk_ranking.py --policy_path=outputs/q_on_branches --rescore=[<other branch points>]
    flowmpc-eval ... --policy.path=outputs/q_on_branches --policy.mode=rerank --policy.rerank_score=q
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor
from tqdm import tqdm

from lerobot_flowmpc import compat
from lerobot_flowmpc.cli_config import parse_cli
from lerobot_flowmpc.paths import check_new_output_dir
from lerobot_flowmpc.policies.flowmpc.modeling_flowmpc import FlowMPCPolicy

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the branch points and their table
from chunk_ranking import print_table, score_chunks  # noqa: E402
from fit_chunk_preference import (  # noqa: E402
    BranchFitConfig,
    flowmpc_config,
    held_out_points,
    joined,
    load_samples,
    write_fitted_policy,
)


@dataclass
class FinetuneQConfig(BranchFitConfig):
    # Adam steps (full batch).
    steps: int = 300
    # Adam learning rate.
    lr: float = 3e-4
    # Weight of the pull toward Q's values before fine-tuning.
    anchor: float = 1.0

    @compat.reports_errors
    def __post_init__(self) -> None:
        super().__post_init__()
        if self.steps < 1 or self.lr <= 0 or self.anchor < 0:
            raise ValueError(f"steps={self.steps}, lr={self.lr}, anchor={self.anchor}: need steps >= 1, lr "
                             "> 0 and anchor >= 0; fix --steps / --lr / --anchor")


def finetune_q(flowmpc: FlowMPCPolicy, points: dict[str, Tensor], steps: int, lr: float, anchor: float
               ) -> None:
    """Fine-tune ``flowmpc``'s Q heads in place on ``points`` (x (P, Dx), proposals (P, K, Hf, A),
    end (P, K))."""
    wm = flowmpc.world_model
    device = next(wm.parameters()).device
    a0 = points["proposals"][:, :, 0].clamp(-1.0, 1.0).to(device)  # (P, K, A): each chunk's first action
    succ = points["end"].to(device, torch.float32)  # (P, K)
    pairs = succ[:, :, None] * (1 - succ[:, None, :])  # (P, K, K): chunk i succeeded, chunk j failed
    if not pairs.any():
        raise ValueError("no branch point has both a successful and a failed chunk: nothing to rank; branch "
                         "more seeds (benchmarks/chunk_ranking.py)")
    with torch.no_grad():
        z = wm.encode(points["x"].to(device))[:, None].expand(-1, a0.shape[1], -1)  # (P, K, Z)
        before = wm.q(z, a0)  # (num_q, P, K)
    opt = torch.optim.Adam(wm.q_parameters(), lr=lr)
    for _ in tqdm(range(steps), desc="Q fine-tuning", leave=False):
        q = wm.q(z, a0)  # (num_q, P, K)
        diff = q[:, :, :, None] - q[:, :, None, :]  # (num_q, P, K, K): Q_i - Q_j
        rank = (torch.nn.functional.softplus(-diff) * pairs).sum() / pairs.sum() / q.shape[0]
        loss = rank + anchor * (q - before).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()


def q_scores(flowmpc: FlowMPCPolicy, points: dict[str, Tensor]) -> Tensor:
    """Rerank's ``q`` score of every saved chunk (``chunk_ranking.score_chunks``): (P, K)."""
    return score_chunks(flowmpc, points["x"], points["proposals"], [], score_q=True)["q"].cpu()


def main(argv: list[str] | None = None) -> FlowMPCPolicy:
    cfg = parse_cli(FinetuneQConfig, argv)
    if cfg.output_dir is not None:
        check_new_output_dir(cfg.output_dir)
    parts = load_samples(cfg.samples)
    flowmpc_config(cfg.policy_path, parts[0]["proposals"].shape[2:])  # a FlowMPC checkpoint of this FM

    def tuned(train: dict[str, Tensor]) -> FlowMPCPolicy:
        flowmpc = FlowMPCPolicy.from_pretrained(cfg.policy_path)  # fresh per fit (nothing random after)
        if train["x"].shape[1] != flowmpc.x_dim:
            raise SystemExit(f"the branch points hold model states of width {train['x'].shape[1]}, the "
                             f"world model of {cfg.policy_path} takes {flowmpc.x_dim}: pass a checkpoint of "
                             "their FM")
        finetune_q(flowmpc, train, cfg.steps, cfg.lr, cfg.anchor)
        return flowmpc

    if len(parts) > 1:
        original = FlowMPCPolicy.from_pretrained(cfg.policy_path)
        print_table(held_out_points(parts, cfg.samples, lambda train, test: {
            "q": q_scores(tuned(train), test), "q before": q_scores(original, test)}),
            f"Q fine-tuned ({cfg.steps} steps, lr {cfg.lr}, anchor {cfg.anchor}), each folder on the others")
    try:
        flowmpc = tuned(joined(parts))
    except ValueError as e:
        raise SystemExit(str(e)) from None
    if cfg.output_dir is not None:
        write_fitted_policy(cfg, flowmpc)  # the fine-tuned Q heads in a copy of the checkpoint
        print(f"wrote {cfg.output_dir}: evaluate with --policy.mode=rerank --policy.rerank_score=q")
    return flowmpc


if __name__ == "__main__":
    main()
