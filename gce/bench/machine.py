"""The machine a benchmark ran on and its practical FLOP limit (float32 matmul GFLOP/s).

The limit is the best run of the fastest of a few GEMM sizes (a large square one, a ViT-like
and a PointNet-like shape), measured in the same process and thread setting as the work it
bounds; achieved/limit ratios in the report divide by it.
"""

from __future__ import annotations

import datetime
import os
import platform
import resource
import sys
from pathlib import Path
from typing import Any

import torch

from gce.bench.timing import seconds, timed

MATMUL_SIZES: dict[str, tuple[int, int, int]] = {
    "2048x2048x2048": (2048, 2048, 2048),
    "2056x384x1536": (2056, 384, 1536),
    "32768x256x256": (32768, 256, 256),
}
"""``(m, k, n)`` of the GEMMs timed for the limit."""


def cpu_name() -> str:
    """The CPU model from ``/proc/cpuinfo`` (or what ``platform`` knows)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def load_average() -> list[float]:
    """The 1, 5 and 15 minute load averages (empty where the OS has none)."""
    try:
        return [round(value, 2) for value in os.getloadavg()]
    except OSError:
        return []


def machine_info(device: str) -> dict[str, Any]:
    """CPU model, cores, library versions, threads, GPU name and the date."""
    info: dict[str, Any] = {
        "date": datetime.date.today().isoformat(),
        "started_at": datetime.datetime.now().isoformat(timespec="seconds"),
        "cpu": cpu_name(),
        "logical_cpus": os.cpu_count(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "device": device,
        "load_average_at_start": load_average(),
    }
    if device == "cuda":
        info["gpu"] = torch.cuda.get_device_name(0)
    return info


def peak_rss_mb(children: bool = False) -> float:
    """Peak resident set size of this process (or of its reaped children), in MB (10^6 bytes).

    ``ru_maxrss`` is in KiB on Linux and bytes on macOS.
    """
    who = resource.RUSAGE_CHILDREN if children else resource.RUSAGE_SELF
    value = resource.getrusage(who).ru_maxrss
    scale = 1 if sys.platform == "darwin" else 1024
    return value * scale / 1e6


def synchronize(device: str) -> None:
    """Wait for queued GPU work (no-op on the CPU)."""
    if device == "cuda":
        torch.cuda.synchronize()


def matmul_limit(
    device: str = "cpu", repeat: int = 5, scale: float = 1.0, clock: str = "wall"
) -> dict[str, Any]:
    """The practical float32 matmul rate: best run of each size, the fastest size wins.

    Args:
        device: ``cpu`` or ``cuda``.
        repeat: Timed runs per size.
        scale: Shrinks every dimension (tests use small GEMMs).
        clock: ``wall`` or ``cpu`` (:func:`gce.bench.timing.seconds`); both rates are recorded.

    Returns:
        Per size ``gflops_best_run`` and ``gflops_median``; ``practical_gflops`` the maximum.
    """
    out: dict[str, Any] = {}
    for name, dims in MATMUL_SIZES.items():
        m, k, n = (max(int(d * scale), 8) for d in dims)
        a = torch.randn(m, k, device=device)
        b = torch.randn(k, n, device=device)

        def run(a=a, b=b) -> None:
            a @ b
            synchronize(device)

        t = timed(run, repeat, warmup=2)
        flop = 2 * m * k * n
        out[name if scale == 1.0 else f"{m}x{k}x{n}"] = {
            "gflops_best_run": flop / seconds(t, clock, best=True) / 1e9,
            "gflops_median": flop / seconds(t, clock) / 1e9,
            "wall_gflops_best_run": flop / t["min_s"] / 1e9,
            "cpu_gflops_best_run": flop / max(t["cpu_min_s"], 1e-9) / 1e9,
        }
    out["practical_gflops"] = max(v["gflops_best_run"] for v in out.values())
    out["clock"] = clock
    return out
