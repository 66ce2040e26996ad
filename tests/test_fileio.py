"""rover_hil.fileio: an atomic write leaves the old file or the new one, with the permissions
``open`` would have given it."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from rover_hil.fileio import NEW_FILE_MODE, atomic_open, write_text_atomic


def _mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


def test_a_new_file_gets_the_mode_open_gives(tmp_path: Path) -> None:
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    made = write_text_atomic(tmp_path / "atomic.txt", "x")
    assert _mode(made) == _mode(plain) == NEW_FILE_MODE


def test_a_replaced_file_keeps_its_mode(tmp_path: Path) -> None:
    p = tmp_path / "report.json"
    p.write_text("old")
    os.chmod(p, 0o640)
    write_text_atomic(p, "new")
    assert p.read_text() == "new" and _mode(p) == 0o640


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path: Path) -> None:
    p = tmp_path / "log.mcap"
    p.write_bytes(b"old")
    with pytest.raises(RuntimeError), atomic_open(p, "wb") as f:
        f.write(b"half")
        raise RuntimeError("disk full")
    assert p.read_bytes() == b"old"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["log.mcap"]
