"""Atomic writes: all or nothing, with the permissions a plain open gives."""

from __future__ import annotations

import os

import pytest

from vihe.io import atomic_open


def test_a_write_is_all_or_nothing_with_ordinary_permissions(tmp_path):
    path = tmp_path / "out.txt"
    with atomic_open(path, "w") as handle:
        handle.write("first")
    mask = os.umask(0)
    os.umask(mask)
    assert path.read_text() == "first" and (path.stat().st_mode & 0o777) == (0o666 & ~mask)
    with pytest.raises(RuntimeError), atomic_open(path, "w") as handle:
        handle.write("second, half")
        raise RuntimeError("crash mid-write")
    assert path.read_text() == "first" and [p.name for p in tmp_path.iterdir()] == ["out.txt"]
