"""Where a training step spends its time: torch.profiler operator table and module times.

:func:`profile_train_step` profiles one step (after a warm-up) with ``torch.profiler`` and
returns the operators with the most self time, and the forward wall time of each top-level
module of the network (from forward hooks, same step). The data path is profiled with cProfile
in :mod:`gce.bench.datamodule`.
"""

from __future__ import annotations

import time
from collections import defaultdict
from typing import Any

import torch
from torch.profiler import ProfilerActivity, profile

from gce.bench.model import BenchModel
from gce.bench.train_step import train_step_callable


def _module_timer(network: torch.nn.Module) -> tuple[dict[str, float], list[Any]]:
    times: dict[str, float] = defaultdict(float)
    starts: dict[str, float] = {}
    handles = []
    for name, child in network.named_children():

        def pre(module, args, name=name) -> None:
            starts[name] = time.perf_counter()

        def post(module, args, output, name=name) -> None:
            times[name] += time.perf_counter() - starts.pop(name, time.perf_counter())

        handles += [child.register_forward_pre_hook(pre), child.register_forward_hook(post)]
    return times, handles


def profile_train_step(model: BenchModel, batch_size: int, limit: int = 15) -> dict[str, Any]:
    """Profile one training step at ``batch_size``.

    Returns:
        ``step_s`` (of the profiled step, profiler overhead included), ``top_ops`` (name,
        calls, self and total CPU ms, share of the summed self time) and
        ``forward_module_s`` (forward wall time per top-level module).
    """
    task, step = train_step_callable(model, batch_size)
    step()  # warm-up
    times, handles = _module_timer(task.network)
    activities = [ProfilerActivity.CPU]
    if model.device == "cuda":
        activities.append(ProfilerActivity.CUDA)
    start = time.perf_counter()
    try:
        with profile(activities=activities) as prof:
            step()
    finally:
        for handle in handles:
            handle.remove()
    elapsed = time.perf_counter() - start
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events) or 1.0
    rows = sorted(events, key=lambda e: e.self_cpu_time_total, reverse=True)[:limit]
    return {
        "batch": batch_size,
        "step_s": elapsed,
        "top_ops": [
            {
                "op": e.key,
                "calls": int(e.count),
                "self_cpu_ms": e.self_cpu_time_total / 1e3,
                "cpu_total_ms": e.cpu_time_total / 1e3,
                "self_share": e.self_cpu_time_total / total,
            }
            for e in rows
        ],
        "forward_module_s": dict(sorted(times.items(), key=lambda kv: -kv[1])),
    }
