"""Artifact lock files: exclusive, refreshed, stale holders taken over, a clear --no-wait."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from gce.pipeline.lock import FileLock, LockHeldError, artifact_lock, stale_after_default


def wait_until(condition, seconds: float = 20.0) -> None:
    deadline = time.monotonic() + seconds
    while not condition():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.01)


def dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def write_foreign_lock(path: Path, host: str, pid: int, age_s: float = 0.0) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    record = {"host": host, "pid": pid, "started": "2026-01-01T00:00:00+00:00", "token": "t0"}
    path.write_text(json.dumps(record))
    if age_s:
        past = time.time() - age_s
        os.utime(path, (past, past))


def test_second_taker_waits_naming_the_holder_then_gets_it(tmp_path: Path) -> None:
    first = FileLock(tmp_path / "x.lock", "artifact pose/abc", poll_s=0.01)
    first.acquire()
    holder = first.holder()
    assert holder is not None and holder.pid == os.getpid()
    assert holder.host == socket.gethostname()
    lines: list[str] = []
    second = FileLock(tmp_path / "x.lock", "artifact pose/abc", poll_s=0.01)
    waiter = threading.Thread(target=second.acquire, kwargs={"log": lines.append})
    waiter.start()
    wait_until(lambda: lines)
    assert not second.held
    assert f"pid {os.getpid()}" in lines[0] and holder.started in lines[0]
    assert "artifact pose/abc" in lines[0] and str(tmp_path / "x.lock") in lines[0]
    first.release()
    waiter.join(20)
    assert second.held and len(lines) == 1
    second.release()
    assert not (tmp_path / "x.lock").exists()


def test_no_wait_fails_with_the_holder_and_the_fix(tmp_path: Path) -> None:
    path = tmp_path / "x.lock"
    with FileLock(path, "artifact pose/abc"), pytest.raises(LockHeldError) as error:
        FileLock(path, "artifact pose/abc").acquire(wait=False)
    message = str(error.value)
    assert "artifact pose/abc is being trained by another process" in message
    assert f"pid {os.getpid()}" in message and "--no-wait" in message


def test_lock_of_a_dead_process_on_this_host_is_taken_over(tmp_path: Path) -> None:
    path = tmp_path / "x.lock"
    write_foreign_lock(path, socket.gethostname(), dead_pid())
    lines: list[str] = []
    lock = FileLock(path, "artifact pose/abc", stale_after_s=3600)
    lock.acquire(wait=False, log=lines.append)
    assert lock.held and "that process is gone" in lines[0]
    assert json.loads(path.read_text())["pid"] == os.getpid()
    lock.release()


def test_lock_not_refreshed_in_time_is_taken_over_even_from_another_host(tmp_path: Path) -> None:
    path = tmp_path / "x.lock"
    write_foreign_lock(path, "other-node", 1, age_s=120)
    with pytest.raises(LockHeldError, match="other-node"):  # fresh enough under a 1 h timeout
        FileLock(path, stale_after_s=3600).acquire(wait=False)
    lines: list[str] = []
    lock = FileLock(path, stale_after_s=60)
    lock.acquire(wait=False, log=lines.append)
    assert "not refreshed for 120 s" in lines[0] and lock.held
    lock.release()


def test_holder_refreshes_so_a_long_training_is_not_stale(tmp_path: Path) -> None:
    path = tmp_path / "x.lock"
    lock = FileLock(path, stale_after_s=60, refresh_s=0.02)
    lock.acquire()
    past = time.time() - 50
    os.utime(path, (past, past))
    wait_until(lambda: time.time() - path.stat().st_mtime < 5)
    lock.release()


def test_a_taken_over_holder_does_not_delete_the_new_lock(tmp_path: Path) -> None:
    path = tmp_path / "x.lock"
    slow = FileLock(path)
    slow.acquire()
    path.unlink()  # as a taker does once it judged `slow` stale
    new = FileLock(path)
    new.acquire(wait=False)
    slow.release()
    assert path.exists() and new.live_holder() is not None
    new.release()


def test_artifact_lock_lives_beside_the_artifact_and_timeout_is_configurable(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    lock = artifact_lock(tmp_path, "pose", "0123")
    assert lock.path == tmp_path / "pose" / ".lock-0123" and "pose/0123" in lock.what
    monkeypatch.setenv("GCE_LOCK_TIMEOUT_S", "42")
    assert stale_after_default() == 42.0
    monkeypatch.setenv("GCE_LOCK_TIMEOUT_S", "soon")
    with pytest.raises(Exception, match="GCE_LOCK_TIMEOUT_S=soon"):
        stale_after_default()
