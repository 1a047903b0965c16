"""Launching one sweep point on this machine: a ``gce fit`` child that dies with the sweep.

A :data:`Launcher` starts one grid point and returns a :class:`Handle` the sweep polls
(:mod:`gce.experiments.sweep`). The default, :func:`launch_subprocess`, runs
``python -m gce fit RECIPE ARGS...`` as a child process that

- runs in its own process group (its own session), so stopping it reaches its DataLoader
  workers too and a Ctrl+C in the terminal goes to the sweep, which then stops its children
  with SIGTERM (``gce fit`` keeps the last epoch-boundary checkpoint and exits 143);
- gets SIGTERM from the kernel when the sweep itself dies, even by SIGKILL (Linux
  ``prctl(PR_SET_PDEATHSIG)``, where available), so no orphan trains on;
- appends to its point's log, with a header per attempt, so a rerun never erases the output
  of the attempt before it.

The SLURM launcher (:mod:`gce.experiments.slurm`) returns the same kind of handle.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import datetime as dt
import os
import signal
import subprocess
import sys
import threading
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Protocol

INTERRUPTED_CODES = frozenset({130, 143, -int(signal.SIGINT), -int(signal.SIGTERM)})
"""Exit codes of a ``gce fit`` stopped by SIGINT / SIGTERM (128 + n), or killed by them (-n)."""
STOP_TIMEOUT_S = 30.0
"""Seconds a stopped child gets to exit after SIGTERM before SIGKILL."""
_PR_SET_PDEATHSIG = 1


class Handle(Protocol):
    """A launched grid point: ``poll()`` returns None while it runs, then its exit code."""

    def poll(self) -> int | None:
        """Return the exit code, or None while running."""

    def terminate(self) -> None:
        """Stop it and wait until it has stopped."""


Launcher = Callable[[Path, Sequence[str], Path, Mapping[str, str]], Handle]
"""``launch(recipe, fit_arguments, log_path, env) -> Handle``; ``fit_arguments`` are the
point's overrides, then ``gce fit`` options such as ``--resume``."""


def fit_command() -> list[str]:
    """The command that runs ``gce fit`` with this interpreter: ``python -m gce fit``."""
    return [sys.executable, "-m", "gce", "fit"]


def _load_prctl() -> Callable[..., int] | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        return libc.prctl
    except (OSError, AttributeError):
        return None


_PRCTL = _load_prctl()


def die_with_parent(parent: int) -> None:
    """In a forked child: ask for SIGTERM when ``parent`` dies; exit if it already has."""
    if _PRCTL is not None:
        _PRCTL(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(128 + int(signal.SIGTERM))


def open_log(log_path: Path, command: Sequence[str]) -> Path:
    """Append an attempt header and the command line to a point's log (created if needed)."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    stamp = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
    with log_path.open("a", encoding="utf-8") as log:
        if log.tell():
            log.write("\n")
        log.write(f"=== attempt started {stamp} (pid {os.getpid()} launched it)\n")
        log.write(f"$ {' '.join(command)}\n")
    return log_path


class ProcessHandle:
    """A ``gce fit`` child process in its own process group, appending to a log file.

    Args:
        command: The command line.
        log_path: Its log; stdout and stderr are appended.
        env: Its environment.
    """

    def __init__(self, command: list[str], log_path: Path, env: Mapping[str, str]) -> None:
        open_log(log_path, command)
        parent = os.getpid()
        with log_path.open("a", encoding="utf-8") as log:
            self._process = subprocess.Popen(
                command,
                stdout=log,
                stderr=subprocess.STDOUT,
                env=dict(env),
                start_new_session=True,
                preexec_fn=lambda: die_with_parent(parent),
            )
        self.pid = self._process.pid

    def poll(self) -> int | None:
        """Return the exit code, or None while running."""
        return self._process.poll()

    def signal(self, signum: int = signal.SIGTERM) -> None:
        """Send ``signum`` to the child's whole process group."""
        if self._process.poll() is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self._process.pid, signum)

    def terminate(self) -> None:
        """SIGTERM the process group; SIGKILL it after :data:`STOP_TIMEOUT_S`."""
        self.signal(signal.SIGTERM)
        try:
            self._process.wait(timeout=STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.signal(signal.SIGKILL)
            self._process.wait()


def launch_subprocess(
    recipe: Path, arguments: Sequence[str], log_path: Path, env: Mapping[str, str]
) -> Handle:
    """Start ``python -m gce fit RECIPE arguments...`` (the default, local launcher)."""
    return ProcessHandle([*fit_command(), str(recipe), *arguments], log_path, env)


class ThreadHandle:
    """Runs ``target() -> exit code`` in a thread (an in-process launcher for tests, notebooks).

    Args:
        target: Returns the exit code; an exception counts as exit code 1.
    """

    def __init__(self, target: Callable[[], int]) -> None:
        self._code: int | None = None

        def body() -> None:
            try:
                self._code = int(target())
            except BaseException:
                self._code = 1

        self._thread = threading.Thread(target=body, daemon=True)
        self._thread.start()

    def poll(self) -> int | None:
        """Return the exit code once the thread ended."""
        return None if self._thread.is_alive() else self._code

    def terminate(self) -> None:
        """Threads cannot be stopped; wait for it."""
        self._thread.join()
