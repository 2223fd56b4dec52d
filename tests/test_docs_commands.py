"""Every command the docs show names options that exist.

A flag renamed in code but not in README.md or docs/results.md sends a reader (or whoever measures the
results again) into a draccus error after a long set-up. This reads each command of the docs (fenced and
indented blocks, continuation lines joined, and inline ones in backticks; inline ``--policy.<field>`` options
too) and checks every ``--<dotted.name>`` against the config dataclass its program parses: a nested field
through nested configs, a registered ``--<field>.type=<name>`` choosing the subclass whose fields the later
flags reach. Values are not parsed (placeholders such as ``<run>`` stand for them); ``--config_path`` files
must exist. The config class of a program that uses ``parse_cli`` is the one it hands to it (caught there,
before any work).
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.metadata
import inspect
import json
import re
import runpy
import sys
import types
import typing
from pathlib import Path

import draccus

import lerobot_flowmpc  # noqa: F401  (registers the maniskill env and both policy types)

ROOT = Path(__file__).resolve().parents[1]
# (docs/failure_cases.md is left out: its commands are wrong on purpose.)
DOCS = ["README.md", "docs/results.md", "docs/results_history.md", "docs/datasets.md", "configs/README.md",
        "configs/fm_pickcube_cpu.md"]
# The programs whose commands are checked: console scripts, benchmark scripts, `python -m` modules.
PROGRAM = re.compile(r"^(?:[A-Z_]+=\S+\s+)*(lerobot-train|lerobot-eval|flowmpc-[a-z-]+|python (?:benchmarks|"
                     r"datasets_scripts)/\w+\.py|python -m lerobot_flowmpc[\w.]*)(?=\s|$)")
FLAG = re.compile(r"(?<!\S)--([A-Za-z_][\w.]*)(?==|\s|$)")
TYPE_VALUE = re.compile(r"(?<!\S)--([\w.]*)\.type=([\w-]+)")
# Read by LeRobot's parser before draccus (the plugin flag by every CLI that loads policies through LeRobot).
LEROBOT_SPECIAL = {"config_path", "policy.path", "policy.discover_packages_path", "help"}


def doc_commands(text: str) -> list[str]:
    """The commands in a Markdown text: lines (continuations joined) and inline code starting with a program
    or with ``--policy.`` (checked as lerobot-train's)."""
    found, pending = [], None
    for raw in text.splitlines():
        line = raw.strip()
        if pending is not None:
            pending += " " + line.removesuffix("\\")
            if not line.endswith("\\"):
                found.append(pending)
                pending = None
        elif PROGRAM.match(line):
            if line.endswith("\\"):
                pending = line.removesuffix("\\")
            else:
                found.append(line)
    for code in (m.group(1).strip() for m in re.finditer(r"`([^`\n]+)`", text)):
        if PROGRAM.match(code):
            found.append(code)
        elif code.startswith("--policy."):  # a policy option alone: as lerobot-train (or any CLI) takes it
            found.append(f"lerobot-train {code}")
    return [c.split(" # ")[0].split("  #")[0] for c in found]  # comments off


SCRIPT_GLOBALS: list[dict] = []  # the globals of the scripts run so far (their classes' type hints need them)


class _Parsed(Exception):
    """Raised by the patched ``parse_cli`` with the config class a program asked it to parse."""


def _parse_cli_class(run) -> type:
    """The config class that ``run()`` hands to ``parse_cli``, wherever it imported it from (stopped there:
    nothing else runs)."""
    from lerobot_flowmpc import cli_config

    def capture(config_class, argv=None):
        if config_class.__module__ == "__main__":  # a script's class: its names die with runpy's module
            SCRIPT_GLOBALS.append(dict(inspect.currentframe().f_back.f_globals))  # runpy clears the original
        raise _Parsed(config_class)

    original = cli_config.parse_cli
    holders = [m for m in list(sys.modules.values()) if getattr(m, "parse_cli", None) is original]
    saved_argv, sys.argv = sys.argv, ["docs"]
    for module in holders:
        module.parse_cli = capture
    try:
        run()
    except _Parsed as parsed:
        return parsed.args[0]
    finally:
        for module in holders:
            module.parse_cli = original
        sys.argv = saved_argv
    raise AssertionError("the program did not call parse_cli")


@functools.cache
def program_config(program: str) -> tuple[type, bool]:
    """(config class, whether LeRobot's parser reads it: ``--policy.path`` / ``--config_path``)."""
    from lerobot.configs.eval import EvalPipelineConfig
    from lerobot.configs.train import TrainPipelineConfig

    from lerobot_flowmpc.online.config import OnlineTrainConfig

    lerobot = {"lerobot-train": TrainPipelineConfig, "lerobot-eval": EvalPipelineConfig,
               "flowmpc-train-online": OnlineTrainConfig}
    if program in lerobot:
        return lerobot[program], True
    if program.startswith("flowmpc-"):
        entry = importlib.metadata.entry_points(group="console_scripts")[program]
        return _parse_cli_class(entry.load()), False
    if program.startswith("python -m "):
        name = program.removeprefix("python -m ")
        return _parse_cli_class(lambda: runpy.run_module(name, run_name="__main__")), False
    return _parse_cli_class(lambda: runpy.run_path(str(ROOT / program.removeprefix("python ")),
                                                   run_name="__main__")), False


def _field_type(cls: type, name: str):
    """The declared type of ``cls.name`` with ``| None`` taken off; None when there is no such field."""
    if not dataclasses.is_dataclass(cls) or name not in {f.name for f in dataclasses.fields(cls)}:
        return None
    owner = next(c for c in cls.__mro__ if name in c.__dict__.get("__annotations__", {}))
    hint = owner.__annotations__[name]
    if isinstance(hint, str):  # `from __future__ import annotations`: evaluate it where it was written
        names = (next(g for g in SCRIPT_GLOBALS if g.get(owner.__name__) is owner)
                 if owner.__module__ == "__main__" else vars(sys.modules[owner.__module__]))
        hint = eval(hint, names)  # noqa: S307 (the repo's own code)
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    return args[0] if typing.get_origin(hint) in (typing.Union, types.UnionType) and len(args) == 1 else hint


def _default_class(cls: type, name: str, declared: type) -> type:
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    if f.default_factory is not dataclasses.MISSING:
        return type(f.default_factory())
    return type(f.default) if dataclasses.is_dataclass(f.default) else declared


def resolves(cls: type, dotted: str, chosen: dict[str, type]) -> bool:
    """Whether ``--<dotted>`` names a field of ``cls``; ``chosen``: prefix -> the subclass its .type names."""
    parts, prefix = dotted.split("."), ""
    for i, part in enumerate(parts):
        if part == "type" and i == len(parts) - 1 and issubclass(cls, draccus.ChoiceRegistry):
            return True
        declared = _field_type(cls, part)
        if declared is None:
            return False
        prefix = f"{prefix}.{part}" if prefix else part
        if i == len(parts) - 1:
            return True
        if typing.get_origin(declared) is dict or declared is dict:
            return True
        if not (isinstance(declared, type) and dataclasses.is_dataclass(declared)):
            return False
        cls = chosen.get(prefix) or _default_class(cls, part, declared)
    return True


def policy_types() -> list[type]:
    """The policy types the docs' checkpoints have: this package's two and LeRobot's baseline, diffusion."""
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    from lerobot_flowmpc.policies.flow_matching.configuration_flow_matching import FlowMatchingConfig
    from lerobot_flowmpc.policies.flowmpc.configuration_flowmpc import FlowMPCConfig

    return [FlowMatchingConfig, FlowMPCConfig, DiffusionConfig]


def unknown_flags(command: str) -> list[str]:
    """The ``--flags`` of ``command`` its program's config does not have (and unknown ``.type`` names)."""
    program = PROGRAM.match(command).group(1)
    cls, lerobot_parser = program_config(program)
    chosen, bad = {}, []
    config_path = re.search(r"--config_path=(\S+)", command)
    if config_path and not config_path.group(1).startswith("<"):
        file = ROOT / config_path.group(1)
        if not file.is_file():
            return [f"--config_path={config_path.group(1)} (no such file)"]
        policy = json.loads(file.read_text()).get("policy", {})
        if "type" in policy:  # the file chooses the policy type the flags beside it reach
            command = f"{command} --policy.type={policy['type']}"
    for prefix, name in TYPE_VALUE.findall(command):
        base = _field_type(cls, prefix) if "." not in prefix else None
        if base is None or not issubclass(base, draccus.ChoiceRegistry):
            continue
        if name not in base.get_known_choices():
            bad.append(f"--{prefix}.type={name} (known: {sorted(base.get_known_choices())})")
        else:
            chosen[prefix] = base.get_choice_class(name)
    for flag in FLAG.findall(command):
        if flag in LEROBOT_SPECIAL and (lerobot_parser or flag != "policy.path"):
            continue
        if chosen.get("policy") is None and flag.startswith("policy.") and flag != "policy.type":
            if any(resolves(t, flag.removeprefix("policy."), {}) for t in policy_types()):
                continue  # a field of the --policy.path checkpoint's type (flowmpc-eval: of every checkpoint)
        if not resolves(cls, flag, chosen):
            bad.append(f"--{flag}")
    return bad


COMMANDS = sorted({(doc, c) for doc in DOCS for c in doc_commands((ROOT / doc).read_text())})


def test_the_docs_show_commands_of_every_kind():
    programs = {PROGRAM.match(c).group(1).split(" ")[0] for _, c in COMMANDS}
    assert {"lerobot-train", "lerobot-eval", "flowmpc-eval", "flowmpc-train-online", "flowmpc-collect",
            "python"} <= programs
    assert len(COMMANDS) > 100


def test_every_flag_in_the_docs_names_an_option():
    bad = {f"{doc}: {command}": unknown for doc, command in COMMANDS if (unknown := unknown_flags(command))}
    assert bad == {}


def test_the_check_finds_a_renamed_flag_and_an_unknown_type():
    assert unknown_flags("flowmpc-eval --n_episodes=2 --policy.trust_radius=0") == []
    assert unknown_flags("flowmpc-eval --n_episode=2") == ["--n_episode"]
    assert unknown_flags("lerobot-train --policy.type=flowmpc --policy.horizon=3 --steps=1") == []
    assert unknown_flags("lerobot-train --policy.type=flow_matching --policy.world_model=latent") == [
        "--policy.world_model"]  # a FlowMPC field on the FM
    assert unknown_flags("lerobot-train --policy.type=flowmpc --policy.fm_steps=3") == ["--policy.fm_steps"]
    assert unknown_flags("python benchmarks/bench_branched_q.py --run_dir=<r> --branch_point=3") == [
        "--branch_point"]
    assert unknown_flags("python -m lerobot_flowmpc.demo --size.type=bench_rgb --size.fm_steps=1") == []
    assert unknown_flags("python -m lerobot_flowmpc.demo --size.type=huge")[0].startswith("--size.type=huge")
    assert unknown_flags("flowmpc-train-online --config_path=configs/nope.json") == [
        "--config_path=configs/nope.json (no such file)"]
