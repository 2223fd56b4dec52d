"""Fit a chunk preference on the branch points ``chunk_ranking.py`` saved, and write it into a copy of a
FlowMPC checkpoint (``lerobot_flowmpc/policies/flowmpc/chunk_preference.py``: a conditional logit over the
FM's own chunks at one state, on each chunk's deviation from their mean over its first ``--steps`` actions;
it reads neither the state nor the world model).

With two or more ``--samples`` folders it first prints a leave-one-folder-out table (fitted on the other
folders, scored on that one's points, in ``chunk_ranking.py``'s columns), the estimate of what the fit does
on branch points it has not seen; then it fits on all of them and, with ``--output_dir``, writes the
checkpoint (every file of ``--policy_path``, its config's ``rerank_preference`` set):

    python benchmarks/fit_chunk_preference.py --policy_path=<run>/checkpoints/last/pretrained_model \\
        --samples=[outputs/chunk_ranking_a,outputs/chunk_ranking_b] --steps=8 --output_dir=outputs/preference
    python benchmarks/chunk_ranking.py --policy_path=outputs/preference --rescore=[<other branch points>]
    flowmpc-eval ... --policy.path=outputs/preference --policy.mode=rerank --policy.rerank_score=preference
"""

from __future__ import annotations

import json
import shutil
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from lerobot_flowmpc import compat
from lerobot_flowmpc.atomic import atomic_dir
from lerobot_flowmpc.cli_config import parse_cli
from lerobot_flowmpc.paths import check_new_output_dir
from lerobot_flowmpc.policies.flowmpc.chunk_preference import fit_preference, preference_scores

sys.path.insert(0, str(Path(__file__).resolve().parent))  # chunk_ranking.py's table and sample files
from chunk_ranking import claim, load_saved, print_table, saved_points  # noqa: E402

FIT_RECORD = "branch_fit.json"  # in a fitted checkpoint: the options it was fitted with


@dataclass
class BranchFitConfig:
    """What every fit on saved branch points reads and writes (here and in finetune_q_on_branches.py)."""

    # The FlowMPC checkpoint (a local pretrained_model folder) a copy of which gets the fitted scorer.
    policy_path: str = ""
    # Output folders of chunk_ranking.py runs (their branch_samples.safetensors), one fold each.
    samples: list[Path] = field(default_factory=list)
    # Where the checkpoint with the fitted scorer goes (a new or empty folder); None: the table only.
    output_dir: Path | None = None

    @compat.reports_errors
    def __post_init__(self) -> None:
        if not self.samples:
            raise ValueError("pass --samples=[<chunk_ranking.py output folders>]")


@dataclass
class FitPreferenceConfig(BranchFitConfig):
    # n, the first actions of each chunk the preference reads (at most the FM horizon).
    steps: int = 8
    # L2 penalty on the weights.
    l2: float = 1e-3

    @compat.reports_errors
    def __post_init__(self) -> None:
        super().__post_init__()
        if self.steps < 1 or self.l2 <= 0:
            raise ValueError(f"steps={self.steps}, l2={self.l2}: need steps >= 1 and l2 > 0; fix --steps / "
                             "--l2")


def load_samples(folders: list[Path]) -> list[dict[str, Tensor]]:
    """Each folder's saved branch points (``chunk_ranking.load_saved``), their chunks all of one shape; a
    branch point in two folders is refused."""
    parts, owner = [], {}
    for folder in folders:
        part = load_saved(folder, "--samples")
        for point in saved_points(part, {}):
            claim(owner, point, folder)
        first = (parts or [part])[0]
        shape, first_shape = tuple(part["proposals"].shape[2:]), tuple(first["proposals"].shape[2:])
        if shape != first_shape or part["x"].shape[1] != first["x"].shape[1]:
            raise SystemExit(f"{folder} holds chunks of shape {shape} (actions x action dim) and states of "
                             f"width {part['x'].shape[1]}, {folders[0]} {first_shape} and "
                             f"{first['x'].shape[1]}: pass branch points of one FM")
        parts.append(part)
    return parts


def joined(parts: list[dict[str, Tensor]]) -> dict[str, Tensor]:
    """The branch points of several folders as one set (their tensors concatenated)."""
    return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}


def held_out_points(parts: list[dict[str, Tensor]], folders: list[Path],
                    fit_and_score: Callable[[dict[str, Tensor], dict[str, Tensor]], dict[str, Tensor]]
                    ) -> list[dict]:
    """Every folder's points ranked by ``fit_and_score(the other folders joined, this folder)`` ({score name:
    (P, K)}), fitted without them."""
    points = []
    for i, part in enumerate(parts):
        try:
            scores = fit_and_score(joined([p for j, p in enumerate(parts) if j != i]), part)
        except ValueError as e:
            raise SystemExit(f"fitted without {folders[i]}: {e}") from None
        points += saved_points(part, scores)
    return points


def flowmpc_config(policy_path: str, chunk_shape: tuple[int, ...] | None = None) -> dict:
    """The checkpoint's config.json, after checking that it is a FlowMPC one whose FM makes chunks of
    ``chunk_shape`` (horizon, action dim), those of the branch points (None: any)."""
    path = Path(policy_path) / "config.json"
    if not path.is_file():
        raise SystemExit(f"--policy_path={policy_path} is no local checkpoint folder (no config.json): pass "
                         "the pretrained_model folder of a FlowMPC run")
    config = json.loads(path.read_text())
    if config.get("type") != "flowmpc":
        raise SystemExit(f"{policy_path} is a {config.get('type')!r} checkpoint: pass a FlowMPC one")
    fm = config["fm_config"]
    shape = (fm["horizon"], fm["output_features"]["action"]["shape"][0])
    if chunk_shape is not None and shape != tuple(chunk_shape):
        raise SystemExit(f"{policy_path}'s FM makes chunks of shape {shape} (actions x action dim), the "
                         f"branch points hold {tuple(chunk_shape)}: pass the checkpoint whose FM made them")
    return config


def record_fit(folder: Path, cfg: Any, name: str = FIT_RECORD) -> None:
    """Write how a checkpoint was fitted (the script's options: samples, steps, ...) as ``name`` in it."""
    (folder / name).write_text(json.dumps(asdict(cfg), default=str, indent=2))


def write_fitted_policy(cfg: Any, policy: Any, name: str = FIT_RECORD) -> None:
    """A copy of ``cfg.policy_path`` (processors, the online run's config) with ``policy``'s config.json and
    model.safetensors and the fit's record ``name``, written to ``cfg.output_dir`` at once."""
    with atomic_dir(cfg.output_dir) as tmp:
        shutil.copytree(cfg.policy_path, tmp, dirs_exist_ok=True)
        policy.save_pretrained(tmp)
        record_fit(tmp, cfg, name)


def write_checkpoint(cfg: FitPreferenceConfig, config: dict, weights: Tensor) -> None:
    """A copy of the checkpoint whose config holds the preference's weights (step-major), and FIT_RECORD."""
    with atomic_dir(cfg.output_dir) as tmp:
        shutil.copytree(cfg.policy_path, tmp, dirs_exist_ok=True)
        config["rerank_preference"] = weights.flatten().tolist()
        (tmp / "config.json").write_text(json.dumps(config, indent=4))
        record_fit(tmp, cfg)


def main(argv: list[str] | None = None) -> Tensor:
    cfg = parse_cli(FitPreferenceConfig, argv)
    if cfg.output_dir is not None:
        check_new_output_dir(cfg.output_dir)
    parts = load_samples(cfg.samples)
    chunk_shape = parts[0]["proposals"].shape[2:]  # (Hf, A)
    if cfg.steps > chunk_shape[0]:
        raise SystemExit(f"--steps={cfg.steps} is longer than the saved chunks ({chunk_shape[0]} actions): "
                         "lower it")
    config = flowmpc_config(cfg.policy_path, chunk_shape) if cfg.output_dir is not None else None

    def fit_and_score(train: dict[str, Tensor], test: dict[str, Tensor]) -> dict[str, Tensor]:
        w = fit_preference(train["proposals"], train["end"], cfg.steps, cfg.l2)  # (n, A)
        return {"preference": preference_scores(test["proposals"], w)}  # (P, K)

    if len(parts) > 1:
        print_table(held_out_points(parts, cfg.samples, fit_and_score),
                    f"preference over the first {cfg.steps} actions, each folder fitted on the others")
    try:
        all_points = joined(parts)
        weights = fit_preference(all_points["proposals"], all_points["end"], cfg.steps, cfg.l2)  # (n, A)
    except ValueError as e:
        raise SystemExit(str(e)) from None
    print(f"weights (first {cfg.steps} actions x action dim), fitted on all {len(parts)} folders:\n{weights}")
    if cfg.output_dir is not None:
        write_checkpoint(cfg, config, weights)
        print(f"wrote {cfg.output_dir}: evaluate with --policy.mode=rerank --policy.rerank_score=preference")
    return weights


if __name__ == "__main__":
    main()
