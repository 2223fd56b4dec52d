"""Atomic writes: build a folder or a file under a hidden temporary name next to its final path, then
rename it into place; point a symlink at a new target by renaming a fresh link over it.

A failure inside the block (or a kill) never leaves a half-written result under the final name, and the
previous content stays intact. Temporary names are ``.<final name>.tmp-<host>-<pid>-<suffix>`` in the final
path's folder (host: a hash of the machine's name, pid: the writing process). A kill leaves its temporary
path behind; the next atomic write to the same final path deletes those whose process is gone: same host,
and a pid that no longer runs (or this process's own pid, when it is not one of its writes in progress).
Temporary paths of live processes, of other machines (a shared file system) and of other final paths are
never touched, so concurrent writers in one folder keep theirs. A folder killed in the middle of replacing
the old one (the old one moved aside, the new one not yet in place) is put back first.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import socket
import tempfile
import threading
import zlib
from collections.abc import Iterator
from pathlib import Path

_HOST = f"{zlib.crc32(socket.gethostname().encode()):08x}"
_ACTIVE: set[str] = set()  # names of this process's temporary paths in use
_ACTIVE_LOCK = threading.Lock()


def _temp_prefix(final: str | Path) -> str:
    """The name prefix of every temporary path this module makes for `final`."""
    return f".{Path(final).name}.tmp-"


def _own_prefix(final: str | Path) -> str:
    """The name prefix of this process's temporary paths for `final` (host and pid in it)."""
    return f"{_temp_prefix(final)}{_HOST}-{os.getpid()}-"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _is_stale(name: str, final: Path) -> bool:
    """Whether `name` is a temporary path for `final` left by a process of this host that is gone."""
    m = re.match(re.escape(_temp_prefix(final)) + r"([0-9a-f]{8})-(\d+)-", name)
    if m is None or m.group(1) != _HOST:
        return False
    pid = int(m.group(2))
    if pid == os.getpid():  # an earlier process with this pid, unless it is a write of ours in progress
        with _ACTIVE_LOCK:
            return name not in _ACTIVE
    return not _pid_alive(pid)


def remove_stale_temps(final: str | Path) -> list[Path]:
    """Delete the temporary paths for `final` that killed processes left (see the module docstring); a
    folder killed mid-swap first gets its old content back at `final`. Returns what was deleted."""
    final = Path(final)
    if not final.parent.is_dir():
        return []
    removed = []
    for path in final.parent.iterdir():
        if not _is_stale(path.name, final):
            continue
        old = path / f"{final.name}.old"
        if path.is_dir() and not path.is_symlink():
            if (old.exists() or old.is_symlink()) and not (final.exists() or final.is_symlink()):
                os.replace(old, final)  # killed between moving the old folder aside and the new one in
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)
        removed.append(path)
    return removed


def remove_stale_temps_in(folder: str | Path) -> list[Path]:
    """`remove_stale_temps` for every final path in `folder` that has temporary paths there."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    finals = {m.group(1) for p in folder.iterdir() if (m := re.match(r"\.(.+?)\.tmp-", p.name))}
    return [path for name in sorted(finals) for path in remove_stale_temps(folder / name)]


@contextlib.contextmanager
def _registered(name: str) -> Iterator[None]:
    """Mark `name` as a temporary path in use by this process while the block runs."""
    with _ACTIVE_LOCK:
        _ACTIVE.add(name)
    try:
        yield
    finally:
        with _ACTIVE_LOCK:
            _ACTIVE.discard(name)


@contextlib.contextmanager
def atomic_dir(final: str | Path, replace: bool = False, create: bool = True) -> Iterator[Path]:
    """Yield a temporary folder path next to `final`; when the block exits normally, rename it to `final`.

    replace: an existing `final` is swapped out for the new folder (and deleted afterwards; it is put back
        if the swap fails). False: an empty `final` folder is taken over, anything else there when the
        block ends raises FileExistsError (one rename, so content written there meanwhile is never lost).
    create: make the yielded folder; False yields a path that does not exist yet, for writers that insist
        on creating their root folder themselves.
    On any error the temporary folder is deleted and `final` is left as it was.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(final)
    with _ACTIVE_LOCK:
        holder = Path(tempfile.mkdtemp(prefix=_own_prefix(final), dir=final.parent))
        _ACTIVE.add(holder.name)
    tmp = holder / final.name
    try:
        if create:
            tmp.mkdir()
        yield tmp
        if not tmp.is_dir():
            raise FileNotFoundError(f"nothing was written to {tmp}; create that folder inside the block "
                                    f"before it ends (it becomes {final})")
        if not replace:
            try:
                os.rename(tmp, final)  # POSIX: succeeds onto nothing or an empty folder, fails otherwise
            except OSError as e:
                if not (final.exists() or final.is_symlink()):
                    raise
                raise FileExistsError(f"{final} already exists and is not an empty folder; kept the new data "
                                      "out of it (remove it or choose another output path)") from e
        elif not (final.exists() or final.is_symlink()):
            os.replace(tmp, final)
        else:
            old = holder / f"{final.name}.old"
            os.replace(final, old)
            try:
                os.replace(tmp, final)
            except BaseException:
                os.replace(old, final)
                raise
    finally:
        shutil.rmtree(holder, ignore_errors=True)
        with _ACTIVE_LOCK:
            _ACTIVE.discard(holder.name)


@contextlib.contextmanager
def atomic_file(final: str | Path) -> Iterator[Path]:
    """Yield a temporary file path next to `final`; when the block exits normally, rename it over `final`.

    The temporary name ends in `final`'s suffix (for writers that pick the format from it). One writer per
    file at a time: the name is unique per process, not per thread. On any error the temporary file is
    deleted and `final` is left as it was.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(final)
    tmp = final.with_name(f"{_own_prefix(final)}file{final.suffix}")
    with _registered(tmp.name):
        try:
            yield tmp
            os.replace(tmp, final)
        finally:
            tmp.unlink(missing_ok=True)


def atomic_symlink(target: str | Path, link: str | Path) -> None:
    """Make `link` a symlink to `target` (a relative target resolves from `link`'s folder), replacing an
    existing link in one rename; on failure the old link is left as it was."""
    link = Path(link)
    remove_stale_temps(link)
    tmp = link.with_name(f"{_own_prefix(link)}link")
    with _registered(tmp.name):
        tmp.unlink(missing_ok=True)  # left by a killed earlier process with the same id
        try:
            tmp.symlink_to(target)
            os.replace(tmp, link)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
