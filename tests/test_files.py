"""Atomic replacement and the writer lock (tisim.core.files)."""

import os
import subprocess
import sys

import pytest

from tisim.core.files import LockError, WriterLock, atomic_write, atomic_write_json, atomic_write_text


def test_atomic_write_keeps_the_old_file_when_the_writer_fails(tmp_path):
    target = tmp_path / "state.json"
    atomic_write_text(target, "old")

    def torn(tmp):
        tmp.write_text("half")
        raise KeyboardInterrupt  # killed mid-write

    with pytest.raises(KeyboardInterrupt):
        atomic_write(target, torn)
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["state.json"]  # no temporary left behind


def test_atomic_json_refuses_nan(tmp_path):
    with pytest.raises(ValueError):
        atomic_write_json(tmp_path / "r.json", {"x": float("nan")})
    assert not (tmp_path / "r.json").exists()


def test_second_writer_refused_and_named(tmp_path):
    lock = tmp_path / "store.lock"
    with WriterLock(lock, "store S"):
        with pytest.raises(LockError, match=rf"store S is being written by another process \(pid {os.getpid()}"):
            WriterLock(lock, "store S").acquire()
    assert not lock.exists()
    with WriterLock(lock, "store S"):  # released: free again
        assert lock.exists()


def test_stale_lock_of_a_dead_process_is_taken_over(tmp_path):
    lock = tmp_path / "store.lock"
    code = f"from tisim.core.files import WriterLock; WriterLock({str(lock)!r}, 'x').acquire(); import os; os._exit(0)"
    subprocess.run([sys.executable, "-c", code], check=True)  # dies holding the lock
    assert lock.exists()
    with WriterLock(lock, "store S") as held:
        assert held._holder()["pid"] == os.getpid()
