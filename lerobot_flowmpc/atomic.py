"""Atomic writes: build a folder or a file under a hidden temporary name next to its final path, then
rename it into place; point a symlink at a new target by renaming a fresh link over it.

A failure inside the block (or a kill) never leaves a half-written result under the final name, and the
previous content stays intact. Temporary names are ``.<final name>.tmp-<suffix>`` in the final path's
folder, so a later run can recognise (and delete) what a killed one left behind.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path


def _temp_prefix(final: str | Path) -> str:
    """The name prefix of every temporary path this module makes for `final`."""
    return f".{Path(final).name}.tmp-"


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
    holder = Path(tempfile.mkdtemp(prefix=_temp_prefix(final), dir=final.parent))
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


@contextlib.contextmanager
def atomic_file(final: str | Path) -> Iterator[Path]:
    """Yield a temporary file path next to `final`; when the block exits normally, rename it over `final`.

    The temporary name ends in `final`'s suffix (for writers that pick the format from it). One writer per
    file at a time: the name is unique per process, not per thread. On any error the temporary file is
    deleted and `final` is left as it was.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f"{_temp_prefix(final)}{os.getpid()}{final.suffix}")
    try:
        yield tmp
        os.replace(tmp, final)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_symlink(target: str | Path, link: str | Path) -> None:
    """Make `link` a symlink to `target` (a relative target resolves from `link`'s folder), replacing an
    existing link in one rename; on failure the old link is left as it was."""
    link = Path(link)
    tmp = link.with_name(f"{_temp_prefix(link)}{os.getpid()}")
    tmp.unlink(missing_ok=True)  # left by a killed earlier process with the same id
    try:
        tmp.symlink_to(target)
        os.replace(tmp, link)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
