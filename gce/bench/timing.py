"""Timing of a callable: warm-ups, then the median and best of a few runs, wall and CPU clock.

Every run records the wall time and this process's CPU time (``time.process_time``: all its
threads). On a dedicated machine with one torch thread the two agree; on a shared, loaded
machine the wall time also counts the time the scheduler gave to other processes, while the
CPU time stays close to what the work costs a dedicated core (cache and memory-bandwidth
sharing still slow it somewhat). ``--clock cpu`` reports rates from the CPU clock.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from typing import Any

CLOCKS = ("wall", "cpu")
"""Clocks a report's rates can come from."""


def timed(fn: Callable[[], Any], repeat: int, warmup: int = 1) -> dict[str, float]:
    """Time ``fn`` after ``warmup`` untimed calls.

    Args:
        fn: The work to time (its result is discarded).
        repeat: Timed calls (at least 1).
        warmup: Untimed calls first (allocator, caches, lazy initialisation).

    Returns:
        Wall clock ``median_s``, ``min_s`` (the least-disturbed run on a shared machine),
        ``max_s``; CPU clock ``cpu_median_s``, ``cpu_min_s``; and ``runs``.
    """
    for _ in range(warmup):
        fn()
    walls, cpus = [], []
    for _ in range(max(repeat, 1)):
        cpu, start = time.process_time(), time.perf_counter()
        fn()
        walls.append(time.perf_counter() - start)
        cpus.append(time.process_time() - cpu)
    return {
        "median_s": statistics.median(walls),
        "min_s": min(walls),
        "max_s": max(walls),
        "cpu_median_s": statistics.median(cpus),
        "cpu_min_s": min(cpus),
        "runs": len(walls),
    }


def seconds(timing: dict[str, float], clock: str, best: bool = False) -> float:
    """The median (or best) seconds of ``timing`` on ``clock`` (``wall`` or ``cpu``)."""
    if clock not in CLOCKS:
        raise ValueError(f"clock must be one of {CLOCKS}, got {clock!r}")
    prefix = "cpu_" if clock == "cpu" else ""
    return timing[f"{prefix}{'min' if best else 'median'}_s"]
