"""jaxact.files: atomic writes of one file and FileTransaction (its crash behaviour: test_crash_safety.py)."""

from __future__ import annotations

import json
import stat

import pytest

from jaxact import files


def test_atomic_writes_replace_the_whole_file_and_leave_no_temporary_file(tmp_path):
    path = tmp_path / "new" / "folder" / "info.json"
    files.atomic_write_json(path, {"fps": 30, "name": "café"})
    assert path.read_text(encoding="utf-8") == json.dumps({"fps": 30, "name": "café"}, indent=4, ensure_ascii=False)
    assert stat.S_IMODE(path.stat().st_mode) == 0o644
    files.atomic_write_text(path, "second")
    files.atomic_write_bytes(tmp_path / "blob.bin", b"\0\1")
    assert path.read_text() == "second" and (tmp_path / "blob.bin").read_bytes() == b"\0\1"
    assert sorted(p.name for p in tmp_path.rglob("*") if p.is_file()) == ["blob.bin", "info.json"]


def test_a_write_that_fails_leaves_the_old_file(tmp_path):
    path = tmp_path / "data.parquet"
    path.write_bytes(b"old")

    def half_then_fail(tmp):
        tmp.write_bytes(b"ne")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        files.atomic_write(path, half_then_fail)
    assert path.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["data.parquet"]


def test_a_transaction_commits_in_order_and_an_aborted_one_changes_nothing(tmp_path):
    (tmp_path / "keep.txt").write_text("kept")
    (tmp_path / "old.txt").write_text("old")
    (tmp_path / "gone.txt").write_text("gone")
    journal = tmp_path / ".journal"
    aborted = files.FileTransaction(tmp_path, journal)
    aborted.stage(tmp_path / "old.txt", lambda tmp: tmp.write_text("never"))
    aborted.abort()
    assert (tmp_path / "old.txt").read_text() == "old" and not list(tmp_path.glob(".*.tmp"))

    transaction = files.FileTransaction(tmp_path, journal)
    transaction.stage(tmp_path / "old.txt", lambda tmp: tmp.write_text("new"))
    transaction.stage(tmp_path / "sub" / "added.txt", lambda tmp: tmp.write_text("added"))
    transaction.delete(tmp_path / "gone.txt")
    transaction.commit()
    assert {p.relative_to(tmp_path).as_posix(): p.read_text() for p in tmp_path.rglob("*") if p.is_file()} == {
        "keep.txt": "kept", "old.txt": "new", "sub/added.txt": "added"}
    assert files.recover(tmp_path, journal) is None and not journal.exists()
    with pytest.raises(RuntimeError, match="already committed"):
        transaction.commit()
