"""Atomic writes: all or nothing, no overwrite without force, usual file modes."""

from __future__ import annotations

import os
import stat

import pytest

from textmesh4d.errors import OutputExistsError
from textmesh4d.fileio import atomic_dir, atomic_path, check_writable, write_json, write_text


def test_failed_write_leaves_the_old_file(tmp_path):
    target = tmp_path / "out.txt"
    write_text(target, "old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("partial")
        raise RuntimeError("writer failed")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]


def test_written_files_get_the_umask_mode(tmp_path):
    mask = os.umask(0o022)
    try:
        path = write_json(tmp_path / "a b ü.json", {"x": 1})
    finally:
        os.umask(mask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o644
    assert path.read_text(encoding="utf-8").strip() == '{\n  "x": 1\n}'


def test_check_writable_refuses_without_force(tmp_path):
    path = tmp_path / "x"
    path.write_text("keep")
    with pytest.raises(OutputExistsError, match="--force"):
        check_writable(path)
    assert check_writable(path, force=True) == path


def test_atomic_dir_replaces_only_when_complete(tmp_path):
    out = tmp_path / "run"
    with atomic_dir(out) as tmp:
        (tmp / "a.txt").write_text("1")
    assert (out / "a.txt").read_text() == "1"
    with pytest.raises(OutputExistsError):
        with atomic_dir(out):
            pass
    with pytest.raises(ValueError), atomic_dir(out, force=True) as tmp:
        (tmp / "b.txt").write_text("2")
        raise ValueError("failed half-way")
    assert sorted(p.name for p in out.iterdir()) == ["a.txt"]
    with atomic_dir(out, force=True) as tmp:
        (tmp / "b.txt").write_text("2")
    assert sorted(p.name for p in out.iterdir()) == ["b.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]
