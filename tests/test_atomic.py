"""Atomic folder/file/symlink writes: success renames into place; any failure keeps the old content and
leaves no temporary path behind."""

import os
from pathlib import Path

import pytest

from lerobot_flowmpc import atomic
from lerobot_flowmpc.atomic import atomic_dir, atomic_file, atomic_symlink


def _names(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def _old_folder(tmp_path: Path) -> Path:
    final = tmp_path / "out"
    final.mkdir()
    (final / "a.txt").write_text("old")
    return final


# ------------------------------------------------------------------------------------------------ folders


def test_dir_is_renamed_into_place(tmp_path: Path):
    final = tmp_path / "sub" / "out"  # the parent is created
    with atomic_dir(final) as tmp:
        assert tmp.is_dir() and tmp.name == "out" and not final.exists()
        (tmp / "a.txt").write_text("new")
    assert (final / "a.txt").read_text() == "new"
    assert _names(final.parent) == ["out"]


def test_dir_failure_inside_block_keeps_old_and_cleans_up(tmp_path: Path):
    final = _old_folder(tmp_path)
    with pytest.raises(RuntimeError, match="boom"), atomic_dir(final, replace=True) as tmp:
        (tmp / "a.txt").write_text("half")
        raise RuntimeError("boom")
    assert _names(final) == ["a.txt"] and (final / "a.txt").read_text() == "old"
    assert _names(tmp_path) == ["out"]


def test_dir_replace_swaps_the_old_folder_out(tmp_path: Path):
    final = _old_folder(tmp_path)
    with atomic_dir(final, replace=True) as tmp:
        (tmp / "b.txt").write_text("new")
    assert _names(final) == ["b.txt"]
    assert _names(tmp_path) == ["out"]


def test_dir_replace_puts_the_old_folder_back_when_the_swap_fails(tmp_path: Path, monkeypatch):
    final = _old_folder(tmp_path)
    real_replace, calls = os.replace, []

    def flaky_replace(src, dst):
        calls.append((Path(src).name, Path(dst).name))
        if len(calls) == 2:  # final -> old worked, new -> final fails
            raise OSError("disk gone")
        real_replace(src, dst)

    monkeypatch.setattr(atomic.os, "replace", flaky_replace)
    with pytest.raises(OSError, match="disk gone"), atomic_dir(final, replace=True) as tmp:
        (tmp / "b.txt").write_text("new")
    assert calls[:2] == [("out", "out.old"), ("out", "out")]
    assert _names(final) == ["a.txt"] and (final / "a.txt").read_text() == "old"
    assert _names(tmp_path) == ["out"]


def test_dir_without_replace_refuses_a_folder_that_appeared(tmp_path: Path):
    final = tmp_path / "out"
    with pytest.raises(FileExistsError, match="out already exists and is not an empty folder"):
        with atomic_dir(final) as tmp:
            (tmp / "b.txt").write_text("new")
            _old_folder(tmp_path)
    assert _names(final) == ["a.txt"]
    assert _names(tmp_path) == ["out"]


def test_dir_without_replace_takes_over_an_empty_folder(tmp_path: Path):
    final = tmp_path / "out"
    final.mkdir()
    with atomic_dir(final) as tmp:
        (tmp / "b.txt").write_text("new")
    assert _names(final) == ["b.txt"]
    assert _names(tmp_path) == ["out"]


def test_dir_create_false_yields_a_path_the_writer_creates(tmp_path: Path):
    final = tmp_path / "ds"
    with atomic_dir(final, create=False) as tmp:
        assert not tmp.exists() and tmp.parent.is_dir() and tmp.name == "ds"
        tmp.mkdir()
        (tmp / "x").write_text("1")
    assert _names(final) == ["x"]
    with pytest.raises(FileNotFoundError, match="nothing was written to"):
        with atomic_dir(tmp_path / "e", create=False):
            pass
    assert _names(tmp_path) == ["ds"]


# ------------------------------------------------------------------------------------------------ files


def test_file_is_renamed_into_place_with_its_suffix_kept(tmp_path: Path):
    final = tmp_path / "curve.png"
    with atomic_file(final) as tmp:
        assert tmp.parent == tmp_path and tmp.name.startswith(".curve.png.tmp-") and tmp.suffix == ".png"
        tmp.write_text("new")
    assert final.read_text() == "new"
    assert _names(tmp_path) == ["curve.png"]


def test_file_failure_inside_block_keeps_old_and_cleans_up(tmp_path: Path):
    final = tmp_path / "curve.json"
    final.write_text("old")
    with pytest.raises(RuntimeError, match="boom"), atomic_file(final) as tmp:
        tmp.write_text("half")
        raise RuntimeError("boom")
    assert final.read_text() == "old"
    assert _names(tmp_path) == ["curve.json"]


# ------------------------------------------------------------------------------------------------ symlinks


def test_symlink_created_then_repointed(tmp_path: Path):
    for name in ("000100", "000200"):
        (tmp_path / name).mkdir()
    link = tmp_path / "last"
    atomic_symlink("000100", link)
    assert os.readlink(link) == "000100"
    atomic_symlink("000200", link)
    assert os.readlink(link) == "000200" and link.resolve() == (tmp_path / "000200").resolve()
    assert _names(tmp_path) == ["000100", "000200", "last"]


def test_symlink_failure_keeps_old_link_and_cleans_up(tmp_path: Path, monkeypatch):
    (tmp_path / "000100").mkdir()
    link = tmp_path / "last"
    atomic_symlink("000100", link)

    def boom(src, dst):
        raise OSError("disk gone")

    monkeypatch.setattr(atomic.os, "replace", boom)
    with pytest.raises(OSError, match="disk gone"):
        atomic_symlink("000200", link)
    assert os.readlink(link) == "000100"
    assert _names(tmp_path) == ["000100", "last"]


def test_stale_temps_in_a_folder_are_removed_for_every_final_but_live_ones_are_kept(tmp_path: Path):
    import subprocess
    import sys

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True).stdout.strip()  # a pid whose process has ended
    live = str(os.getppid())
    for name in (f".000100.tmp-{atomic._HOST}-{dead}-a", f".last.tmp-{atomic._HOST}-{dead}-b"):
        (tmp_path / name).mkdir()
    (tmp_path / f".000200.tmp-{atomic._HOST}-{live}-c").mkdir()
    (tmp_path / f".000300.tmp-00000000-{dead}-d").mkdir()  # another machine's: never touched
    (tmp_path / "000100").mkdir()
    removed = atomic.remove_stale_temps_in(tmp_path)
    assert sorted(p.name for p in removed) == [f".000100.tmp-{atomic._HOST}-{dead}-a",
                                               f".last.tmp-{atomic._HOST}-{dead}-b"]
    assert _names(tmp_path) == sorted(["000100", f".000200.tmp-{atomic._HOST}-{live}-c",
                                       f".000300.tmp-00000000-{dead}-d"])
    assert atomic.remove_stale_temps_in(tmp_path / "missing") == []
