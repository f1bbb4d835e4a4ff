"""Atomic replacement, file modes, stale temporaries and the writer lock (tisim.core.files)."""

import os
import signal
import stat
import subprocess
import sys
import textwrap
import time

import pytest

from tisim.core import files
from tisim.core.files import (
    LockError,
    WriterLock,
    atomic_write,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    sweep_temporaries,
)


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


# ---- file modes: the umask's, not mkstemp's 0600 --------------------------------------------------------

@pytest.mark.parametrize("umask", [0o022, 0o002, 0o077, 0o027])
def test_atomic_writes_get_the_mode_the_umask_asks_for(tmp_path, umask):
    code = textwrap.dedent(f"""
        import os, sys
        os.umask({umask})
        from tisim.core.files import atomic_write_bytes, atomic_write_json, WriterLock
        atomic_write_bytes(sys.argv[1] + "/a.bin", b"x")
        atomic_write_json(sys.argv[1] + "/b.json", {{"k": 1}})
        with WriterLock(sys.argv[1] + "/writer.lock", "x"):  # (removed at release: its mode is read while held)
            print(os.stat(sys.argv[1] + "/writer.lock").st_mode & 0o777)
        with open(sys.argv[1] + "/plain", "w"):
            pass
    """)
    lock_mode = subprocess.run([sys.executable, "-c", code, str(tmp_path)], check=True, capture_output=True,
                               text=True).stdout
    plain = stat.S_IMODE((tmp_path / "plain").stat().st_mode)
    assert plain == 0o666 & ~umask and int(lock_mode) == plain
    for name in ("a.bin", "b.json"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == plain, name


# ---- stale temporaries of killed writers ----------------------------------------------------------------

def _killed_writer(tmp_path, target_name: str):
    """A process killed (SIGKILL) in the middle of an atomic write of ``target_name``: its temporary stays."""
    code = textwrap.dedent(f"""
        import os, sys, time
        from tisim.core.files import atomic_write
        def slow(tmp):
            tmp.write_bytes(b"x" * 100000)
            print("writing", flush=True)
            time.sleep(60)
        atomic_write(sys.argv[1] + "/{target_name}", slow)
    """)
    process = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    assert process.stdout.readline().strip() == "writing"
    process.send_signal(signal.SIGKILL)
    process.wait()
    leftovers = list(tmp_path.glob(f".{target_name}.*.tmp"))
    assert len(leftovers) == 1
    return leftovers[0]


@pytest.mark.parametrize("start", ["next write of the target", "writer lock of the folder", "sweep of the folder"])
def test_a_killed_writers_temporary_is_swept_at_the_next_start(tmp_path, start):
    leftover = _killed_writer(tmp_path, "train_state.pt")
    if start == "next write of the target":
        atomic_write_bytes(tmp_path / "train_state.pt", b"new")
        assert (tmp_path / "train_state.pt").read_bytes() == b"new"
    elif start == "writer lock of the folder":
        with WriterLock(tmp_path / "writer.lock", "model directory"):
            pass
    else:
        assert sweep_temporaries(tmp_path) == [leftover]
    assert not leftover.exists()


def test_a_live_writers_temporary_is_left_alone(tmp_path):
    seen = []

    def write(tmp):
        assert sweep_temporaries(tmp_path) == []  # our own, flock-ed: not stale
        assert sweep_temporaries(tmp_path / "t.bin") == []
        seen.append(tmp.exists())
        tmp.write_bytes(b"done")

    atomic_write(tmp_path / "t.bin", write)
    assert seen == [True] and (tmp_path / "t.bin").read_bytes() == b"done"


def test_sweeping_removes_only_temporaries(tmp_path):
    keep = [tmp_path / "a.tmp", tmp_path / "model.json", tmp_path / ".hidden"]
    for path in keep:
        path.write_text("x")
    stale = tmp_path / ".model.json.abc123.tmp"
    stale.write_text("x")  # a writer of an earlier version, killed (no flock)
    assert sweep_temporaries(tmp_path) == [stale]
    assert all(path.exists() for path in keep)


# ---- the writer lock -------------------------------------------------------------------------------------

def test_second_writer_refused_and_named(tmp_path):
    lock = tmp_path / "store.lock"
    with WriterLock(lock, "store S"):
        with pytest.raises(LockError, match=rf"store S is being written by another process \(pid {os.getpid()}"):
            WriterLock(lock, "store S").acquire()
    assert not lock.exists()  # released
    with WriterLock(lock, "store S") as held:  # free again
        assert held.held and held._holder()["pid"] == os.getpid()


def test_a_lock_file_left_by_an_exited_process_is_free(tmp_path):
    lock = tmp_path / "store.lock"
    code = f"from tisim.core.files import WriterLock; WriterLock({str(lock)!r}, 'x').acquire(); import os; os._exit(0)"
    subprocess.run([sys.executable, "-c", code], check=True)  # dies holding the lock
    assert lock.exists()
    with WriterLock(lock, "store S") as held:
        assert held._holder()["pid"] == os.getpid()


@pytest.mark.parametrize("record", ["", "{torn", '{"pid": 1, "host": "elsewhere", "command": "x"}', "[1, 2]"])
def test_what_the_lock_file_holds_decides_nothing(tmp_path, record):
    lock = tmp_path / "store.lock"
    lock.write_text(record)  # an empty, torn, foreign or odd record, with no process holding the flock
    with WriterLock(lock, "store S") as held:
        assert held._holder()["pid"] == os.getpid()


def test_a_sigkilled_holder_frees_the_lock_at_once_zombie_or_not(tmp_path):
    lock = tmp_path / "store.lock"
    code = f"""from tisim.core.files import WriterLock; import time
WriterLock({str(lock)!r}, 'x').acquire(); print("held", flush=True); time.sleep(60)"""
    process = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert process.stdout.readline().strip() == "held"
    with pytest.raises(LockError, match=rf"pid {process.pid}"):
        WriterLock(lock, "store S").acquire()
    process.send_signal(signal.SIGKILL)
    deadline = time.monotonic() + 2.0
    while True:  # not reaped yet: a zombie, which os.kill(pid, 0) still counts as alive
        try:
            with WriterLock(lock, "store S"):
                break
        except LockError:
            assert time.monotonic() < deadline, "the killed holder's lock was not freed"
            time.sleep(0.01)
    assert process.poll() is not None or os.path.exists(f"/proc/{process.pid}")
    process.wait()


RACE = textwrap.dedent("""
    import multiprocessing as mp, sys, time
    from tisim.core.files import LockError, WriterLock

    def worker(path, barrier, inside, most, lock, taken):
        barrier.wait()
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                with WriterLock(path, "store"):
                    with lock:
                        inside.value += 1
                        most.value = max(most.value, inside.value)
                    time.sleep(0.002)
                    with lock:
                        inside.value -= 1
                    taken.value += 1
                    return
            except LockError:
                time.sleep(0.001)

    if __name__ == "__main__":
        context = mp.get_context("fork")
        count = int(sys.argv[2])
        barrier, lock = context.Barrier(count), context.Lock()
        inside, most, taken = context.Value("i", 0), context.Value("i", 0), context.Value("i", 0, lock=True)
        workers = [context.Process(target=worker, args=(sys.argv[1], barrier, inside, most, lock, taken))
                   for _ in range(count)]
        for w in workers:
            w.start()
        for w in workers:
            w.join()
        print(most.value, taken.value)
""")


def test_many_simultaneous_writers_never_hold_the_lock_together(tmp_path):
    script = tmp_path / "race.py"
    script.write_text(RACE)
    count = 64
    result = subprocess.run([sys.executable, str(script), str(tmp_path / "writer.lock"), str(count)],
                            capture_output=True, text=True, timeout=300, check=True)
    most, taken = map(int, result.stdout.split())
    assert most == 1 and taken == count  # each of 64 held it once, never two at a time


def test_an_unopenable_lock_file_is_a_clear_error(tmp_path):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        if os.access(folder, os.W_OK):
            pytest.skip("running as root: permissions are not enforced")
        with pytest.raises(LockError, match="cannot open its lock file"):
            WriterLock(folder / "writer.lock", "store S").acquire()
    finally:
        folder.chmod(0o700)


def test_the_umask_is_read_once_at_import():
    assert files.file_mode() == 0o666 & ~files._UMASK


def test_two_generate_runs_started_together_never_both_write(tmp_path):
    out = tmp_path / "d.zarr"
    command = [sys.executable, "-m", "tisim.cli", "generate", "seed", "--out", str(out), "--plants", "4",
               "--set", "grid.t_end=0.02", "--set", "dataset.batch_plants=1"]
    env = {**os.environ, "TISIM_ARCH": "cpu"}
    runs = [subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
            for _ in range(2)]
    results = [(run.wait(timeout=300), *run.communicate()) for run in runs]
    wrote = [stdout for code, stdout, _ in results if code == 0 and ", 4 new)" in stdout]
    refused = [stderr for code, _, stderr in results if code == 1 and "being written by another process" in stderr]
    found_complete = [stdout for code, stdout, _ in results if code == 0 and ", 0 new)" in stdout]
    assert len(wrote) == 1 and len(refused) + len(found_complete) == 1, results
