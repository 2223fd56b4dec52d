"""`parse_cli`: a config dataclass from the command line, the way `lerobot-train` reads its own.

Every option is `--<field>=<value>`, nested configs are `--<field>.<subfield>=<value>`, `--config_path=<file>`
(JSON or YAML with the same keys, nested as objects) gives the values flags beside it override, and `--help`
prints every option with its one-line comment and its default (LeRobot's `parser.print_scoped_help`). What
goes wrong while parsing ends the program with one line naming the bad value and a non-zero exit status.
A field that holds one of several registered configs (a `draccus.ChoiceRegistry`, e.g. `env: EnvConfig`) is
chosen with `--<field>.type=<name>`; without it, `--<field>.<subfield>` flags (and `--help`) apply to the
field's default (`default_choices`).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from lerobot_flowmpc import compat


@dataclass
class EpisodeEvalConfig:
    """The evaluation episodes of a training run, ``--eval.<field>`` (as ``lerobot-train``'s
    ``--eval.n_episodes`` / ``--eval.batch_size``); how often is the run's own ``--eval_freq``."""

    # Episodes per evaluation (seeds seed, seed + 1, ...).
    n_episodes: int = 10
    # Parallel envs for evaluation.
    batch_size: int = 1
    # First seed of the evaluation episodes (kept away from the training seeds).
    seed: int = 100_000

    @compat.reports_errors
    def __post_init__(self) -> None:
        for name in ("n_episodes", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"eval.{name}={getattr(self, name)}: must be >= 1; fix --eval.{name}")


def default_choices(config_class: type) -> dict[str, str]:
    """``{field: registered name of its default}`` for the fields of a config dataclass declared as a
    `ChoiceRegistry` base (``env: EnvConfig``), not for those declared as one concrete config."""
    import dataclasses
    import typing

    import draccus

    hints = typing.get_type_hints(config_class)
    choices = {}
    for f in dataclasses.fields(config_class):
        if f.default_factory is dataclasses.MISSING:
            continue
        declared, default = hints[f.name], type(f.default_factory())
        registry = isinstance(declared, type) and issubclass(declared, draccus.ChoiceRegistry)
        if registry and declared is not default:
            choices[f.name] = declared.get_choice_name(default)
    return choices


def with_default_choices(config_class: type, args: list[str]) -> list[str]:
    """``args`` plus ``--<field>.type=<default>`` for each choice field that flags (or ``--help``) reach but
    no ``--<field>.type`` names; with ``--config_path`` the file says the type."""
    if any(a == "--config_path" or a.startswith("--config_path=") for a in args):
        return args
    helping = "--help" in args or "-h" in args
    added = [f"--{name}.type={choice}" for name, choice in default_choices(config_class).items()
             if not any(a.startswith(f"--{name}.type") for a in args)
             and (helping or any(a.startswith(f"--{name}.") for a in args))]
    return [*added, *args]


def parse_cli[T](config_class: type[T], argv: Sequence[str] | None = None) -> T:
    """Parse `argv` (default `sys.argv[1:]`) into a `config_class` with draccus.

    `--help` prints the options and exits 0; an unreadable `--config_path`, a value of the wrong type or one
    a config's `__post_init__` refuses exits with `error: <message>` (status 1).
    """
    import draccus
    import yaml

    from lerobot.configs import parser

    args = with_default_choices(config_class, list(sys.argv[1:] if argv is None else argv))
    if "--help" in args or "-h" in args:
        parser.print_scoped_help(config_class, args)
        raise SystemExit(0)
    config_path = parser.parse_arg("config_path", args)
    if config_path is not None:
        if not Path(config_path).is_file():
            raise SystemExit(f"error: --config_path={config_path} is not a file")
        args = parser.filter_arg("config_path", args)
    try:
        return draccus.parse(config_class=config_class, config_path=config_path, args=args,
                             exit_on_error=False)
    except (draccus.utils.DraccusException, yaml.YAMLError, ValueError, TypeError) as err:
        raise compat.parse_failure(err) from None  # one line (none more if __post_init__ printed it)


__all__ = ["EpisodeEvalConfig", "default_choices", "parse_cli", "with_default_choices"]
