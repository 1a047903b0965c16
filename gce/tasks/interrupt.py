"""Stop ``gce fit`` cleanly on SIGINT / SIGTERM, and hold signals while a commit is written.

Training is resumable at epoch boundaries (``last.ckpt`` in the stage's run directory, written
atomically by Lightning after every epoch; every sample's randomness is seeded from
``(seed, epoch, index)``), so a signal does not need to finish anything: it stops the run at
once. :func:`stop_on_signals` installs handlers that raise :class:`Interrupted` in the main
thread. ``Interrupted`` is a ``BaseException`` like ``KeyboardInterrupt`` (no
``except Exception`` swallows it) but not a ``KeyboardInterrupt``, which Lightning converts
into ``sys.exit(1)``: it travels through Lightning's ``on_exception`` hooks and the artifact
store's clean-up up to ``gce fit``, which prints where the checkpoint is and exits with
128 + the signal number (130 for SIGINT, 143 for SIGTERM).

Lightning's own SIGTERM handler stays in place (it composes with ours and tells DDP child
processes); the few steps that must not be cut in half (renaming a finished artifact into
the store) run inside :func:`deferred`, which holds a signal until the block ends.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Iterator
from pathlib import Path
from types import FrameType

__all__ = ["SIGNALS", "Interrupted", "deferred", "stop_on_signals"]

SIGNALS: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM)
"""The signals ``gce fit`` turns into :class:`Interrupted`."""


class Interrupted(BaseException):
    """``gce fit`` received SIGINT or SIGTERM.

    The pipeline and the trainer fill in where it happened as the exception passes them.

    Args:
        signum: The signal number.

    Attributes:
        signum: The signal number.
        stage: The stage that was running (None before the first stage started).
        run_dir: That stage's run directory.
        completed_epochs: Epochs the interrupted ``Trainer.fit`` had completed.
        max_epochs: The stage's epoch budget.
    """

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum
        self.stage: str | None = None
        self.run_dir: Path | None = None
        self.completed_epochs: int | None = None
        self.max_epochs: int | None = None

    @property
    def signal_name(self) -> str:
        """``SIGINT`` / ``SIGTERM``."""
        return signal.Signals(self.signum).name

    @property
    def exit_code(self) -> int:
        """The shell convention for death by a signal: 128 + its number."""
        return 128 + self.signum


class _State:
    owner: int | None = None  # pid whose main thread gets Interrupted
    depth = 0  # nesting of deferred() blocks
    pending: int | None = None  # a signal held by deferred()
    fired = False  # Interrupted was raised: later signals are ignored while shutting down


def _handler(signum: int, frame: FrameType | None) -> None:
    if os.getpid() != _State.owner:
        # a forked DataLoader worker (it shares the terminal's process group): behave as the
        # default handlers would; torch's worker loop exits quietly on KeyboardInterrupt
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        os._exit(128 + signum)
    if _State.fired:
        return
    if _State.depth:
        _State.pending = signum
        return
    _State.fired = True
    raise Interrupted(signum)


@contextlib.contextmanager
def stop_on_signals() -> Iterator[None]:
    """Raise :class:`Interrupted` in the main thread on SIGINT / SIGTERM within the block.

    Outside the main thread (a notebook's worker thread) signals cannot be handled and the
    block runs unchanged. The previous handlers are restored on exit.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {signum: signal.getsignal(signum) for signum in SIGNALS}
    _State.owner, _State.depth, _State.pending, _State.fired = os.getpid(), 0, None, False
    for signum in SIGNALS:
        signal.signal(signum, _handler)
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler if handler is not None else signal.SIG_DFL)
        _State.owner = None


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """Hold SIGINT / SIGTERM until the block has finished, then raise :class:`Interrupted`.

    For short steps that must complete once begun (a rename pair that commits an artifact).
    Without :func:`stop_on_signals` around it, it changes nothing.
    """
    _State.depth += 1
    try:
        yield
    finally:
        _State.depth -= 1
        if not _State.depth and _State.pending is not None and not _State.fired:
            signum, _State.pending, _State.fired = _State.pending, None, True
            raise Interrupted(signum)
