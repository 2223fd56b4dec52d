"""``flowmpc-eval --config_path=<file>.json``: a JSON file holding the same settings as the flags, turned
into those flags (``config_file_argv``) and merged with the command line's (``expand_config_path``)."""

from __future__ import annotations

import json
from pathlib import Path

CONFIG_KEYS = {
    "env": "dict of --env.<field> values (type defaults to maniskill)",
    "policies": 'list of {"path": ..., "label": ...} (one --policy.path/--label pair each)',
    "policy_overrides": "dict of --policy.<field> values applied to every checkpoint",
    "modes": "list of FlowMPC planner modes",
    "train_dir": "list of lerobot-train output dirs (curves over checkpoints)",
    "n_episodes": "int",
    "batch_size": "int",
    "seed": "int",
    "device": "str or null",
    "output_dir": "str or null",
}
LIST_FLAGS = (("--policy.path", "--label"), ("--train_dir",))  # the command line's replace the file's


def _flag_value(value) -> str:
    """A JSON value as draccus reads it on the command line."""
    if isinstance(value, str):
        return value
    return json.dumps(value).replace(" ", "")  # true/false/null, numbers, [a,b] lists


def config_file_argv(path: str | Path) -> list[str]:
    """The flags a ``flowmpc-eval`` JSON config file stands for (keys: ``CONFIG_KEYS``)."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SystemExit(f"cannot read --config_path={path} ({e}): pass a JSON file such as "
                         "configs/eval_pickcube_cpu.json") from e
    if not isinstance(data, dict):
        raise SystemExit(f"--config_path={path} must hold a JSON object with keys from {sorted(CONFIG_KEYS)}")
    unknown = sorted(set(data) - set(CONFIG_KEYS))
    if unknown:
        raise SystemExit(f"--config_path={path}: unknown key(s) {unknown}; allowed: {sorted(CONFIG_KEYS)}")
    for key in ("env", "policy_overrides"):
        if not isinstance(data.get(key, {}), dict):
            raise SystemExit(f"--config_path={path}: '{key}' must be an object ({CONFIG_KEYS[key]})")
    for key in ("policies", "modes", "train_dir"):
        if not isinstance(data.get(key, []), list):
            raise SystemExit(f"--config_path={path}: '{key}' must be a list ({CONFIG_KEYS[key]})")
    argv = [f"--env.{k}={_flag_value(v)}" for k, v in data.get("env", {}).items()]
    policies = data.get("policies", [])
    if any(not isinstance(e, dict) or "path" not in e for e in policies):
        raise SystemExit(
            f"--config_path={path}: each 'policies' entry needs a \"path\" (and optionally a \"label\")"
        )
    labelled = ["label" in e for e in policies]
    if any(labelled) and not all(labelled):
        raise SystemExit(f"--config_path={path}: give every 'policies' entry a \"label\", or none")
    for entry in policies:
        argv.append(f"--policy.path={entry['path']}")
        if "label" in entry:
            argv.append(f"--label={entry['label']}")
    argv += [f"--policy.{k}={_flag_value(v)}" for k, v in data.get("policy_overrides", {}).items()]
    argv += [f"--train_dir={d}" for d in data.get("train_dir", [])]
    if data.get("modes"):
        argv.append("--modes=" + ",".join(data["modes"]))
    argv += [f"--{k}={data[k]}" for k in ("n_episodes", "batch_size", "seed", "device", "output_dir")
             if data.get(k) is not None]
    return argv


def expand_config_path(argv: list[str]) -> list[str]:
    """Replace ``--config_path=<file>`` by the file's flags; flags given beside it override the file's
    (scalars and --env.* by order, --policy.path/--label and --train_dir lists by replacement)."""
    cli, path = [], None
    it = iter(argv)
    for a in it:
        if a.startswith("--config_path="):
            path = a.split("=", 1)[1]
        elif a == "--config_path":
            path = next(it, None)
            if path is None:
                raise SystemExit("--config_path needs a value: --config_path=<file>.json")
        else:
            cli.append(a)
    if path is None:
        return cli
    file_argv = config_file_argv(path)
    for group in LIST_FLAGS:
        if any(a == f or a.startswith(f + "=") for a in cli for f in group):
            file_argv = [a for a in file_argv if not any(a.startswith(f + "=") for f in group)]
    return file_argv + cli
