"""Lock files that work on a shared filesystem: one trainer per artifact hash.

Two ``gce fit`` of the same stage (two shells, two sweep points, two SLURM jobs on different
nodes sharing the store over NFS) must not train the same artifact side by side: both would
write one run directory's logs and race for the store. :class:`FileLock` is taken before a
stage trains and released when it ends (:mod:`gce.pipeline.runner`).

Why not ``fcntl``/``flock``: POSIX advisory locks are per process and per host, and on NFS
depend on a lock daemon that is often missing or broken. The lock here is a plain file:

- **taken** by creating it with ``O_CREAT | O_EXCL`` (atomic on local filesystems and on
  NFSv3+), with the holder's host, pid, start time and a random token as JSON;
- **refreshed** by a daemon thread that touches its mtime every :attr:`FileLock.refresh_s`;
- **stale** when its holder is dead (same host, and that pid no longer exists) or it has not
  been refreshed for :attr:`FileLock.stale_after_s` (a crashed or partitioned host; the
  default is :data:`DEFAULT_STALE_S`, or ``GCE_LOCK_TIMEOUT_S`` from the environment);
- **taken over** when stale, through a second short-lived ``<lock>.break`` file made with
  ``O_EXCL``, so two processes that both see the stale lock cannot both remove it.

The second process waits, printing once who holds the lock (host, pid, start time);
``wait=False`` (``gce fit --no-wait``) raises :class:`LockHeldError` instead.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as dt
import json
import os
import secrets
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import TracebackType

from gce.errors import UserError

DEFAULT_STALE_S = 300.0
"""A lock not refreshed for this long is stale (its holder crashed or lost the filesystem)."""
TIMEOUT_ENV = "GCE_LOCK_TIMEOUT_S"
"""Environment variable that overrides :data:`DEFAULT_STALE_S` (seconds)."""
_BREAK_STALE_S = 30.0  # a ``.break`` file older than this belongs to a dead taker


class LockHeldError(UserError):
    """The lock is held by a live process and the caller asked not to wait."""


@dataclasses.dataclass(frozen=True)
class Holder:
    """Who holds a lock file, read from it.

    Attributes:
        host: Host name of the holder.
        pid: Its process id.
        started: When it took the lock (ISO 8601, UTC).
        token: Random token of this acquisition.
        age_s: Seconds since the lock file was last refreshed.
    """

    host: str
    pid: int
    started: str
    token: str
    age_s: float

    def describe(self) -> str:
        """``host H, pid P, since T``."""
        return f"host {self.host}, pid {self.pid}, since {self.started}"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def stale_after_default() -> float:
    """:data:`DEFAULT_STALE_S`, or ``GCE_LOCK_TIMEOUT_S`` when set.

    Raises:
        UserError: ``GCE_LOCK_TIMEOUT_S`` is not a positive number.
    """
    text = os.environ.get(TIMEOUT_ENV)
    if not text:
        return DEFAULT_STALE_S
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if value <= 0:
        raise UserError(
            f"{TIMEOUT_ENV}={text}: give the lock timeout in seconds, a positive number "
            f"(default {DEFAULT_STALE_S:.0f})."
        )
    return value


class FileLock:
    """An exclusive lock file, refreshed while held, that a stale holder loses.

    Args:
        path: The lock file (its folder is created).
        what: What the lock protects, for messages (e.g. ``artifact pose/0123abcd``).
        stale_after_s: A lock not refreshed for this long is stale (default
            :func:`stale_after_default`).
        refresh_s: Seconds between refreshes (default a quarter of ``stale_after_s``).
        poll_s: Seconds between attempts while waiting.
    """

    def __init__(
        self,
        path: str | Path,
        what: str = "",
        stale_after_s: float | None = None,
        refresh_s: float | None = None,
        poll_s: float = 1.0,
    ) -> None:
        self.path = Path(path)
        self.what = what or str(self.path)
        self.stale_after_s = stale_after_s if stale_after_s is not None else stale_after_default()
        self.refresh_s = refresh_s if refresh_s is not None else self.stale_after_s / 4
        self.poll_s = poll_s
        self.host = socket.gethostname()
        self._token: str | None = None
        self._stop = threading.Event()
        self._refresher: threading.Thread | None = None

    # ------------------------------------------------------------------ inspection
    def holder(self) -> Holder | None:
        """Return the current holder, or None when the lock file does not exist."""
        try:
            stat = self.path.stat()
            data = json.loads(self.path.read_text(encoding="utf-8"))
            return Holder(
                str(data["host"]),
                int(data["pid"]),
                str(data["started"]),
                str(data["token"]),
                max(0.0, time.time() - stat.st_mtime),
            )
        except FileNotFoundError:
            return None
        except (OSError, ValueError, KeyError, TypeError):
            # being written right now, or garbage: judge it by its age alone
            try:
                age = max(0.0, time.time() - self.path.stat().st_mtime)
            except FileNotFoundError:
                return None
            return Holder("?", -1, "?", "", age)

    def is_stale(self, holder: Holder) -> bool:
        """Whether ``holder`` is dead (same host, pid gone) or has not refreshed in time."""
        if holder.age_s > self.stale_after_s:
            return True
        return holder.host == self.host and holder.pid > 0 and not _alive(holder.pid)

    def live_holder(self) -> Holder | None:
        """The holder if the lock is held by a live process (not stale), else None."""
        holder = self.holder()
        return holder if holder is not None and not self.is_stale(holder) else None

    @property
    def held(self) -> bool:
        """Whether this object holds the lock."""
        return self._token is not None

    # ------------------------------------------------------------------ acquiring
    def _try_create(self) -> bool:
        token = secrets.token_hex(8)
        record = {
            "host": self.host,
            "pid": os.getpid(),
            "started": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
            "token": token,
            "what": self.what,
        }
        try:
            descriptor = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(descriptor, "w", encoding="utf-8") as handle:
            json.dump(record, handle)
            handle.flush()
            os.fsync(handle.fileno())
        self._token = token
        return True

    def _break(self, seen: Holder) -> None:
        """Remove the stale lock ``seen`` unless someone else is already doing so."""
        breaker = self.path.with_name(self.path.name + ".break")
        try:
            descriptor = os.open(breaker, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            with contextlib.suppress(FileNotFoundError):
                if time.time() - breaker.stat().st_mtime > _BREAK_STALE_S:
                    breaker.unlink()  # its taker died mid-way
            time.sleep(min(self.poll_s, 0.05))  # another taker is at it: look again shortly
            return
        os.close(descriptor)
        try:
            current = self.holder()
            if current is not None and current.token == seen.token and self.is_stale(current):
                with contextlib.suppress(FileNotFoundError):
                    self.path.unlink()
        finally:
            with contextlib.suppress(FileNotFoundError):
                breaker.unlink()

    def acquire(self, wait: bool = True, log: Callable[[str], None] | None = None) -> None:
        """Take the lock, waiting for a live holder (or failing with ``wait=False``).

        Args:
            wait: Wait while a live process holds it; False raises :class:`LockHeldError`.
            log: Printer for the one "waiting" line and for take-overs.

        Raises:
            LockHeldError: ``wait`` is False and a live process holds the lock.
        """
        if self.held:
            raise RuntimeError(f"{self.path} is already held by this FileLock")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        told: str | None = None
        while not self._try_create():
            holder = self.holder()
            if holder is None:
                continue  # released meanwhile
            if self.is_stale(holder):
                if log is not None:
                    why = (
                        f"not refreshed for {holder.age_s:.0f} s"
                        if holder.age_s > self.stale_after_s
                        else "that process is gone"
                    )
                    log(f"taking over the stale lock of {self.what} ({holder.describe()}: {why})")
                self._break(holder)
                continue
            if not wait:
                raise LockHeldError(
                    f"{self.what} is being trained by another process ({holder.describe()}; "
                    f"lock file {self.path}). Wait for it (rerun without --no-wait), or stop "
                    f"that process; a lock not refreshed for {self.stale_after_s:.0f} s is "
                    "taken over."
                )
            if log is not None and told != holder.token:
                log(
                    f"waiting for {self.what}: another process is training it "
                    f"({holder.describe()}; lock file {self.path})"
                )
                told = holder.token
            time.sleep(self.poll_s)
        self._stop.clear()
        self._refresher = threading.Thread(target=self._refresh, daemon=True)
        self._refresher.start()

    def _refresh(self) -> None:
        token = self._token
        while not self._stop.wait(self.refresh_s):
            holder = self.holder()
            if holder is None or holder.token != token:
                return  # taken over (we looked dead): nothing of ours to refresh
            with contextlib.suppress(OSError):
                os.utime(self.path)

    def release(self) -> None:
        """Release the lock (only if this object still holds it)."""
        if not self.held:
            return
        self._stop.set()
        if self._refresher is not None and self._refresher is not threading.current_thread():
            self._refresher.join()
        holder = self.holder()
        if holder is not None and holder.token == self._token:
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()
        self._token = None

    @contextlib.contextmanager
    def hold(self, wait: bool = True, log: Callable[[str], None] | None = None) -> Iterator[None]:
        """Hold the lock for a ``with`` block (see :meth:`acquire`)."""
        self.acquire(wait, log)
        try:
            yield
        finally:
            self.release()

    def __enter__(self) -> FileLock:
        self.acquire()
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        value: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.release()


def artifact_lock(store_root: str | Path, stage: str, digest: str, **options: float) -> FileLock:
    """The lock of artifact ``stage/digest``: ``<store>/<stage>/.lock-<digest>``.

    Args:
        store_root: The artifact store's root.
        stage: Stage name.
        digest: Artifact hash.
        **options: :class:`FileLock` options (``stale_after_s``, ``refresh_s``, ``poll_s``).
    """
    path = Path(store_root) / stage / f".lock-{digest}"
    return FileLock(path, f"artifact {stage}/{digest}", **options)


def is_rank_zero() -> bool:
    """Whether this process is global rank 0 (or not distributed at all).

    Under DDP every rank runs ``gce fit``; only rank 0 takes artifact locks, or rank 1 would
    wait for the lock rank 0 holds while rank 0 waits for rank 1 to join the process group.
    Reads the variables torchrun (``RANK``), SLURM (``SLURM_PROCID``) and Lightning's
    subprocess launcher (``LOCAL_RANK``, ``NODE_RANK``) set.
    """
    return all(
        os.environ.get(k, "0") == "0" for k in ("RANK", "SLURM_PROCID", "LOCAL_RANK", "NODE_RANK")
    )
