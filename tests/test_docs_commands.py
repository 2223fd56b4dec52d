"""Every command the docs show names options that exist.

A flag renamed in code but not in README.md or docs/ sends a reader (or whoever measures the results again)
into a draccus error after a long set-up. This reads each command of the docs (code lines, continuations
joined, a program anywhere in them as in ``accelerate launch $(which lerobot-train) ...``; inline code, also
across a line break; inline ``--policy.<field>`` options) and checks every ``--<dotted.name>`` against the
config dataclass its program hands to ``draccus.parse`` (caught there, before any work): a nested field
through nested configs, a registered ``--<field>.type=<name>`` (or the ``--config_path`` file's) choosing the
subclass whose fields the later flags reach. Values are not parsed (placeholders such as ``<run>`` stand for
them); ``--config_path`` files must exist.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.metadata
import json
import re
import runpy
import sys
import types
import typing
from pathlib import Path
from unittest import mock

import draccus

import lerobot_flowmpc  # noqa: F401  (registers the maniskill env and both policy types)

ROOT = Path(__file__).resolve().parents[1]
# docs/failure_cases.md is left out: its commands are wrong on purpose.
DOCS = sorted({ROOT / "README.md", *ROOT.glob("docs/*.md"), *ROOT.glob("configs/*.md")}
              - {ROOT / "docs/failure_cases.md"})
# The programs whose commands are checked: console scripts, benchmark scripts, `python -m` modules.
PROGRAM = re.compile(r"(?:^|(?<=[\s(]))(lerobot-[a-z]+|flowmpc-[a-z-]+|python (?:benchmarks|datasets_scripts)"
                     r"/\w+\.py|python -m lerobot_flowmpc[\w.]*)(?=[\s)]|$)")
FLAG_TOKEN = re.compile(r"(?:^|(?<=[\s\[(]))--(\S+)")
NAME = re.compile(r"[A-Za-z_][\w.]*")


def _is_code(raw: str, fenced: bool) -> bool:
    return fenced or raw.startswith("    ")


def doc_commands(text: str) -> tuple[list[str], list[str]]:
    """(the commands in a Markdown text, its code lines with options but no program: unchecked options).

    Code is a fenced block or a line indented by 4; a command runs from its program to the line's end, over
    continuation lines. Inline code starting with a program or with ``--policy.`` (as lerobot-train takes it)
    counts too."""
    found, orphans, pending, fenced, prose = [], [], None, False, []
    for raw in text.splitlines():
        line = raw.split(" # ")[0].split("  #")[0].strip()  # comments off
        if raw.lstrip().startswith("```"):
            fenced = not fenced
            continue
        if line.startswith("#") and _is_code(raw, fenced):
            continue  # a comment line in a block
        if not _is_code(raw, fenced):
            prose.append(raw)
            if pending is None:
                continue
        if pending is not None:
            pending += " " + line.removesuffix("\\")
            if not line.endswith("\\"):
                found.append(" ".join(pending.split()))
                pending = None
        elif program := PROGRAM.search(line):
            command = line[program.start():]
            if command.endswith("\\"):
                pending = command.removesuffix("\\")
            else:
                found.append(command)
        elif FLAG_TOKEN.search(line) and not re.match(r"[A-Z_]+=", line):  # a shell variable may hold flags
            orphans.append(line)
    for code in (" ".join(m.group(1).split()) for m in re.finditer(r"`([^`]+)`", "\n".join(prose))):
        if PROGRAM.match(code):
            found.append(code)
        elif code.startswith("--policy."):
            found.append(f"lerobot-train {code}")
    return found, orphans


class _Parsed(BaseException):
    """Raised by the patched ``draccus.parse`` with the config class (a program's ``except Exception`` passes
    it on)."""


SCRIPT_GLOBALS: list[dict] = []  # the globals of the scripts run so far (their classes' type hints need them)


@functools.cache
def program_config(program: str) -> tuple[type, set[str]]:
    """(the config class ``program`` parses, its ``--<field>.path`` flags that LeRobot's parser reads)."""
    def capture(config_class, *args, **kwargs):
        if config_class.__module__ == "__main__":  # a script's class: runpy clears its names afterwards
            SCRIPT_GLOBALS.append(dict(vars(sys.modules["__main__"])))
        raise _Parsed(config_class)

    if program.startswith("python -m "):
        run = functools.partial(runpy.run_module, program.removeprefix("python -m "), run_name="__main__",
                                alter_sys=True)
    elif program.startswith("python "):
        run = functools.partial(runpy.run_path, str(ROOT / program.removeprefix("python ")),
                                run_name="__main__")
    else:
        run = importlib.metadata.entry_points(group="console_scripts")[program].load()
    with mock.patch.object(draccus, "parse", capture), mock.patch.object(sys, "argv", ["docs"]):
        try:
            run()
        except _Parsed as parsed:
            cls = parsed.args[0]
            paths = getattr(cls, "__get_path_fields__", lambda: [])()  # LeRobot's --policy.path and the like
            return cls, {f"{field}.path" for field in paths}
    raise AssertionError(f"{program} did not call draccus.parse")


def _field_type(cls: type, name: str):
    """The declared type of ``cls.name`` with ``| None`` taken off; None when there is no such field."""
    if not dataclasses.is_dataclass(cls) or name not in {f.name for f in dataclasses.fields(cls)}:
        return None
    owner = next(c for c in cls.__mro__ if name in c.__dict__.get("__annotations__", {}))
    hint = owner.__annotations__[name]
    if isinstance(hint, str):  # `from __future__ import annotations`: evaluated where it was written
        names = (next(g for g in SCRIPT_GLOBALS if g.get(owner.__name__) is owner)
                 if owner.__module__ == "__main__" else vars(sys.modules[owner.__module__]))
        hint = eval(hint, names)
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    return args[0] if typing.get_origin(hint) in (typing.Union, types.UnionType) and len(args) == 1 else hint


def _is_choice(declared) -> bool:
    return isinstance(declared, type) and issubclass(declared, draccus.ChoiceRegistry)


def resolves(cls: type, dotted: str, chosen: dict[str, type], need_type: bool = False) -> bool:
    """Whether ``--<dotted>`` names a field of ``cls``; ``chosen``: prefix -> the subclass its .type names;
    ``need_type``: a choice field's subfields need its .type (LeRobot's parser has no default choice)."""
    parts, prefix = dotted.split("."), ""
    for i, part in enumerate(parts):
        if part == "type" and i == len(parts) - 1 and _is_choice(cls):
            return True
        declared = _field_type(cls, part)
        if declared is None:
            return False
        prefix = f"{prefix}.{part}" if prefix else part
        if i == len(parts) - 1 or typing.get_origin(declared) is dict or declared is dict:
            return True
        if not (isinstance(declared, type) and dataclasses.is_dataclass(declared)):
            return False
        if _is_choice(declared) and prefix not in chosen and need_type:
            return False
        f = next(f for f in dataclasses.fields(cls) if f.name == part)
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        cls = chosen.get(prefix) or (type(default) if dataclasses.is_dataclass(default) else declared)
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
    cls, path_flags = program_config(program)
    lerobot_parser = bool(path_flags)
    flags = []
    for token in FLAG_TOKEN.findall(command):
        name = token.split("=")[0].rstrip(")],;'\"")
        if name and "<" not in name and name != "...":
            flags.append((name, token.partition("=")[2]))
    bad = [f"--{name} (not an option name)" for name, _ in flags if not NAME.fullmatch(name)]
    flags = [(name, value) for name, value in flags if NAME.fullmatch(name)]
    types_given = {name.removesuffix(".type"): value for name, value in flags if name.endswith(".type")}
    config_path = dict(flags).get("config_path")
    if config_path and not config_path.startswith("<"):
        if not (ROOT / config_path).is_file():
            return [f"--config_path={config_path} (no such file)"]
        for key, value in json.loads((ROOT / config_path).read_text()).items():
            if isinstance(value, dict) and "type" in value:  # the file's choice, unless a flag makes another
                types_given.setdefault(key, value["type"])
    chosen = {}
    for prefix, name in types_given.items():
        base = _field_type(cls, prefix) if "." not in prefix else None
        if not _is_choice(base):
            continue
        if name not in base.get_known_choices():
            bad.append(f"--{prefix}.type={name} (known: {sorted(base.get_known_choices())})")
        else:
            chosen[prefix] = base.get_choice_class(name)
    abbreviated = " ... " in f" {command} "  # `lerobot-train ... --steps=8000`: the other flags left out
    for flag, _ in flags:
        if flag in path_flags or flag in ("config_path", "help") or (
                lerobot_parser and flag == "policy.discover_packages_path"):
            continue
        if (_field_type(cls, "policy") is not None and "policy" not in chosen and flag.startswith("policy.")
                and flag != "policy.type"):
            if any(resolves(t, flag.removeprefix("policy."), {}) for t in policy_types()):
                continue  # a field of the --policy.path checkpoint's type (flowmpc-eval: of every checkpoint)
        if not resolves(cls, flag, chosen, need_type=lerobot_parser and not abbreviated):
            bad.append(f"--{flag}")
    return bad


COMMANDS = sorted({(doc.relative_to(ROOT).as_posix(), command) for doc in DOCS
                   for command in doc_commands(doc.read_text())[0]})


def test_the_docs_show_commands_of_every_kind():
    programs = {PROGRAM.match(c).group(1).split(" ")[0] for _, c in COMMANDS}
    assert {"lerobot-train", "lerobot-eval", "flowmpc-eval", "flowmpc-train-online", "flowmpc-collect",
            "python"} <= programs
    assert len(COMMANDS) > 150
    orphans = {doc.name: o for doc in DOCS if (o := doc_commands(doc.read_text())[1])}
    assert orphans == {}  # code lines with options but no program this test knows


def test_every_flag_in_the_docs_names_an_option():
    bad = {f"{doc}: {command}": unknown for doc, command in COMMANDS if (unknown := unknown_flags(command))}
    assert bad == {}


def test_commands_are_read_from_blocks_inline_code_and_wrapped_spans():
    text = ("Run `flowmpc-eval --n_episodes=2\n--seed=3` or `--policy.horizon=3`; lerobot-eval --x=1\n\n"
            "```bash\naccelerate launch --multi_gpu $(which lerobot-train) --steps=1 \\\n"
            "    --batch_size=2   # a comment --no\n# --commented=1\n--loose=1\n```\n\n"
            "    OMP_NUM_THREADS=1 python benchmarks/paired_runs.py --runs=[a]\n")
    commands, orphans = doc_commands(text)
    assert commands == ["lerobot-train) --steps=1 --batch_size=2",
                        "python benchmarks/paired_runs.py --runs=[a]", "flowmpc-eval --n_episodes=2 --seed=3",
                        "lerobot-train --policy.horizon=3"]
    assert orphans == ["--loose=1"]


def test_the_check_finds_a_renamed_flag_and_an_unknown_type():
    assert unknown_flags("flowmpc-eval --n_episodes=2 --policy.trust_radius=0") == []
    assert unknown_flags("flowmpc-eval --n_episode=2") == ["--n_episode"]
    assert unknown_flags("flowmpc-eval --n-episodes=2 [--dataset.privat=true]") == [
        "--n-episodes (not an option name)", "--dataset.privat"]
    assert unknown_flags("lerobot-train --policy.type=flowmpc --policy.horizon=3 --steps=1") == []
    assert unknown_flags("lerobot-train --policy.type=flow_matching --policy.world_model=latent") == [
        "--policy.world_model"]  # a FlowMPC field on the FM
    assert unknown_flags("lerobot-train --config_path=configs/fm_pickcube_paper.json --policy.type=flowmpc "
                         "--policy.world_model=latent") == []  # the flag's type, not the file's
    assert unknown_flags("lerobot-train --env.task=PickCube-v1") == ["--env.task"]  # LeRobot: no default env
    assert unknown_flags("lerobot-train ... --env.task=PickCube-v1") == []  # its type in the flags left out
    assert unknown_flags("python benchmarks/bench_branched_q.py --run_dir=<r> --branch_point=3") == [
        "--branch_point"]
    assert unknown_flags("python benchmarks/bench_branched_q.py --policy.horizon=3") == ["--policy.horizon"]
    assert unknown_flags("python -m lerobot_flowmpc.demo --size.type=bench_rgb --size.fm_steps=1") == []
    assert unknown_flags("python -m lerobot_flowmpc.demo --size.type=huge")[0].startswith("--size.type=huge")
    assert unknown_flags("flowmpc-train-online --config_path=configs/nope.json") == [
        "--config_path=configs/nope.json (no such file)"]
