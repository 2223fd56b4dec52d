"""``flowmpc-eval``'s options: one draccus config, ``EvalConfig``, read as ``lerobot-eval`` reads its own.

``--env.*`` and ``--policy.path`` are named as in ``lerobot-eval``; ``--config_path=<file>.json`` (or YAML,
the same keys nested as objects) gives values that flags beside it override. List options take
``[a,b]``, ``a,b`` or the flag repeated (``--policy.path=a --policy.path=b``); any other
``--policy.<field>=<value>`` overrides that field of every checkpoint's config (``policy.overrides``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from lerobot.envs.configs import EnvConfig

from lerobot_flowmpc.cli_config import parse_cli
from lerobot_flowmpc.compat import reports_errors
from lerobot_flowmpc.envs.configuration_maniskill import ManiSkillEnvConfig
from lerobot_flowmpc.policies.flowmpc.configuration_flowmpc import MODES as PLANNER_MODES


@dataclass
class EvalPolicyConfig:
    """The checkpoints compared (``--policy.path``, as in ``lerobot-eval``) and what is changed in them."""

    # Checkpoints to evaluate: pretrained_model folders or Hub ids, one or a list (--policy.path=[a,b]).
    path: list[str] = field(default_factory=list)
    # Config overrides for every checkpoint, "--<field>=<value>" (on the command line: --policy.<field>=...).
    overrides: list[str] = field(default_factory=list)


@dataclass
class EvalConfig:
    """Everything ``flowmpc-eval`` needs: what to evaluate, where, on which seeds, and where results go."""

    # The env every checkpoint runs in (--env.type=maniskill --env.task=... as in lerobot-eval).
    env: EnvConfig = field(default_factory=ManiSkillEnvConfig)
    # The checkpoints (--policy.path) and the overrides of their configs.
    policy: EvalPolicyConfig = field(default_factory=EvalPolicyConfig)
    # Names of the --policy.path checkpoints in tables, one per path; empty: derived from each path.
    label: list[str] = field(default_factory=list)
    # FlowMPC planner modes: each flowmpc checkpoint is evaluated once per mode; empty: its own mode.
    modes: list[str] = field(default_factory=list)
    # lerobot-train output folders: every checkpoints/<step> is evaluated and curves.png drawn.
    train_dir: list[str] = field(default_factory=list)
    # Episodes per checkpoint.
    n_episodes: int = 50
    # Parallel envs per rollout.
    batch_size: int = 1
    # First env seed (episode i uses seed + i), disjoint from demonstration (0+) and online (10000+) seeds.
    seed: int = 100_000
    # Policy device; None: the checkpoint's.
    device: str | None = None
    # Where results go, a new or empty folder; None: outputs/eval/<date>/<time>_flowmpc_eval.
    output_dir: Path | None = None

    @reports_errors
    def __post_init__(self) -> None:
        for name in ("n_episodes", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)}: must be >= 1; fix --{name}")
        if self.label and len(self.label) != len(self.policy.path):
            raise ValueError(f"got {len(self.label)} --label for {len(self.policy.path)} --policy.path: give "
                             "one per path or none")
        bad = [m for m in self.modes if m not in PLANNER_MODES]
        if bad:
            raise ValueError(f"unknown planner mode(s) {bad} in --modes: choose from {PLANNER_MODES}")
        bad = [o for o in self.policy.overrides if not o.startswith("--") or "=" not in o]
        if bad:
            raise ValueError(f"policy.overrides {bad}: write each as '--<field>=<value>'")


LIST_FLAGS = ("--policy.path", "--label", "--modes", "--train_dir")
OWN_POLICY_FIELDS = ("path", "overrides")


def _as_list(value: str) -> str:
    """``a`` / ``a,b`` -> ``[a,b]`` (draccus's list syntax); ``[...]`` is kept."""
    return value if value.startswith("[") else "[" + value + "]"


def normalize_argv(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """Split off the ``--policy.<field>`` overrides and write every list flag once, in draccus's syntax.

    ``--policy.path=a --label=x --policy.path=b --policy.mode=rerank`` ->
    (``["--policy.path=[a,b]", "--label=[x]"]``, ``["--mode=rerank"]``)."""
    rest, overrides, lists = [], [], {}
    for arg in argv:
        name, sep, value = arg.partition("=")
        if sep and name in LIST_FLAGS:
            lists.setdefault(name, []).append(value[1:-1] if value.startswith("[") else value)
        elif sep and name.startswith("--policy.") and name[len("--policy."):] not in OWN_POLICY_FIELDS:
            overrides.append("--" + arg[len("--policy."):])
        else:
            rest.append(arg)
    rest += [f"{name}={_as_list(','.join(v for v in values if v))}" for name, values in lists.items()]
    return rest, overrides


def parse_eval_cli(argv: Sequence[str] | None = None) -> EvalConfig:
    """The command line (default ``sys.argv[1:]``) -> ``EvalConfig``; bad input ends it with one line."""
    import sys

    args, overrides = normalize_argv(list(sys.argv[1:] if argv is None else argv))
    cfg = parse_cli(EvalConfig, args)
    cfg.policy.overrides = [*cfg.policy.overrides, *overrides]
    return cfg


__all__ = ["LIST_FLAGS", "PLANNER_MODES", "EvalConfig", "EvalPolicyConfig", "normalize_argv",
           "parse_eval_cli"]
