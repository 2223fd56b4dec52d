"""Checks of user-given paths, made before any long work starts, each failing with one line naming the
path and the fix: an output folder that cannot be written, a path that is neither local nor a Hub id."""

from __future__ import annotations

import os
from pathlib import Path


def check_new_output_dir(path: str | Path, flag: str = "--output_dir") -> Path:
    """`path` as a Path, after checking that it is new (or an empty folder) and that it can be made and
    renamed onto (results are written next to it first: `atomic.atomic_dir`); else `SystemExit` with one
    line. Creates nothing."""
    path = Path(path)
    if path.is_dir() and any(path.iterdir()):
        raise SystemExit(f"{flag}={path} exists and is not empty: pass a new {flag}")
    _check_can_make(path, flag)
    return path


def check_writable_dir(path: str | Path, flag: str = "--output_dir") -> Path:
    """`path` as a Path, after checking that files can be made in it (an existing folder) or that it can be
    made; else `SystemExit` with one line. Creates nothing."""
    path = Path(path)
    if path.is_dir():
        if not os.access(path, os.W_OK | os.X_OK):
            raise SystemExit(f"{flag}={path}: cannot write in it (permission denied): pass a writable {flag}")
        return path
    _check_can_make(path, flag)
    return path


def _check_can_make(path: Path, flag: str) -> None:
    """`SystemExit` unless `path` (not a file) can be made: its first existing ancestor is a writable
    folder."""
    if path.exists() and not path.is_dir():
        raise SystemExit(f"{flag}={path} is a file, not a folder: pass a new folder")
    ancestor = path.absolute().parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise SystemExit(f"{flag}={path}: {ancestor} is a file, not a folder: pass another {flag}")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise SystemExit(
            f"{flag}={path}: cannot write in {ancestor} (permission denied): pass a writable {flag}"
        )


def hub_id_like(name: str | Path) -> bool:
    """Whether `name` could be a Hugging Face Hub repo id ("user/name"), not only a local path."""
    text = str(name)
    return text.count("/") == 1 and not text.startswith(("/", ".", "~")) and not text.endswith("/")


def missing_path_message(name: str | Path, what: str) -> str | None:
    """None when `name` exists locally; else why it is not found, e.g. "'x' is not a local folder" (and,
    when it could be one, "nor a Hub repo id"), for errors about `what` (a checkpoint, a dataset)."""
    if Path(name).expanduser().exists():
        return None
    hub = " and no Hub repo of that id could be read" if hub_id_like(name) else ""
    return f"{str(name)!r} is not a local {what}{hub}"
