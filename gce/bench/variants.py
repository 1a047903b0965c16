"""Inference of the same network three other ways: compiled, in bfloat16, and without context.

- ``compile``: :meth:`gce.models.gce_pose.GCEPoseNet.compile_dense` (``torch.compile`` of the
  dense blocks, the recipe's ``trainer.compile``); the first call's extra time is the
  compilation and is reported apart from the steady-state time.
- ``bf16``: the forward under ``torch.autocast(dtype=torch.bfloat16)``, what
  ``trainer.precision: bf16-mixed`` runs; deviations of the pose outputs from float32.
- ``context``: the cost of the global context (paper §3.2-3.3): the same recipe's network
  with prior ``none`` and fusion ``none`` (Table 2 row 0; at the paper configuration the
  network of ``recipes/agpose_housecat.yaml``, AG-Pose inside gce) against the full network,
  per object at the same batch and clock.

All run in eval mode on the encoder's cached tokens at batch 8 unless said otherwise; times
follow :mod:`gce.bench.timing`. On a CPU, bf16 and compile figures say little about a GPU:
the JSON marks them ``needs_gpu_to_mean_anything``.
"""

from __future__ import annotations

import contextlib
import math
import time
from typing import Any

import torch

from gce.bench.inference import cached_image_tokens
from gce.bench.model import BenchModel
from gce.bench.timing import seconds, timed


def _forward_on_tokens(model: BenchModel, batch_size: int, seed: int = 8) -> tuple[Any, Any]:
    network = model.network.eval()
    batch = model.batch(batch_size, train=False, seed=seed)
    with torch.inference_mode():
        tokens = network.image_tokens(batch[network.image_encoder.input_key]).clone()
    return network, (batch, tokens)


def _run(network: Any, batch: Any, tokens: Any, autocast: bool = False) -> Any:
    context = (
        torch.autocast(device_type=tokens.device.type, dtype=torch.bfloat16)
        if autocast
        else contextlib.nullcontext()
    )
    with cached_image_tokens(network, tokens), torch.inference_mode(), context:
        return network.forward_batch(batch)


def deviation(reference: Any, other: Any) -> dict[str, float]:
    """Largest differences of the pose outputs: rotation angle (degrees), t and s (m)."""
    relative = reference.rotation.double().transpose(1, 2) @ other.rotation.double()
    trace = relative.diagonal(dim1=1, dim2=2).sum(-1)
    angle = torch.rad2deg(torch.arccos(((trace - 1) / 2).clamp(-1, 1)))
    return {
        "rotation_deg_max": float(angle.max()),
        "translation_m_max": float((reference.translation - other.translation).abs().max()),
        "size_m_max": float((reference.size - other.size).abs().max()),
        "keypoint_nocs_max": float((reference.keypoint_nocs - other.keypoint_nocs).abs().max()),
    }


def measure_bf16(model: BenchModel, batch_size: int, repeat: int, clock: str) -> dict[str, Any]:
    """float32 against bfloat16 autocast: time per object and output deviations."""
    network, (batch, tokens) = _forward_on_tokens(model, batch_size)
    fp32 = timed(lambda: _run(network, batch, tokens), repeat)
    bf16 = timed(lambda: _run(network, batch, tokens, autocast=True), repeat)
    reference = _run(network, batch, tokens)
    lowered = _run(network, batch, tokens, autocast=True)
    return {
        "batch": batch_size,
        "clock": clock,
        "fp32_ms_per_object": 1e3 * seconds(fp32, clock) / batch_size,
        "bf16_ms_per_object": 1e3 * seconds(bf16, clock) / batch_size,
        "speedup": seconds(fp32, clock) / seconds(bf16, clock),
        "deviation": deviation(reference, lowered),
        "needs_gpu_to_mean_anything": True,
    }


def measure_compile(
    model: BenchModel, batch_size: int, repeat: int, clock: str, backend: str = "inductor"
) -> dict[str, Any]:
    """Eager against ``compile_dense``: compilation time, steady time, output deviation."""
    network, (batch, tokens) = _forward_on_tokens(model, batch_size)
    eager = timed(lambda: _run(network, batch, tokens), repeat)
    reference = _run(network, batch, tokens)
    network.compile_dense(backend=backend)
    start_wall, start_cpu = time.perf_counter(), time.process_time()
    first = _run(network, batch, tokens)
    first_s = {"wall": time.perf_counter() - start_wall, "cpu": time.process_time() - start_cpu}
    compiled = timed(lambda: _run(network, batch, tokens), repeat)
    steady = seconds(compiled, clock)
    return {
        "batch": batch_size,
        "clock": clock,
        "eager_ms_per_object": 1e3 * seconds(eager, clock) / batch_size,
        "compiled_ms_per_object": 1e3 * steady / batch_size,
        "speedup": seconds(eager, clock) / steady,
        "compile_s": first_s[clock] - steady,
        "compile_wall_s": first_s["wall"],
        "backend": backend,
        "deviation": deviation(reference, first),
        "needs_gpu_to_mean_anything": True,
    }


def baseline_overrides(config: str, feature_dim: int) -> tuple[str, tuple[str, ...]]:
    """The recipe and overrides of the network without global context (Table 2 row 0)."""
    if config == "paper":
        return "agpose", ()
    return config, (
        "~pose.prior",
        "pose.prior={name: none}",
        "~pose.fusion",
        f"pose.fusion={{name: none, feature_dim: {feature_dim}}}",
    )


def measure_context_cost(
    model: BenchModel,
    baseline: BenchModel,
    batch_size: int,
    repeat: int,
    clock: str,
    with_encoder: bool = True,
) -> dict[str, Any]:
    """Per-object inference of the full network over that of the context-free baseline."""
    times = {}
    for name, bench_model in (("full", model), ("without_context", baseline)):
        network = bench_model.network.eval()
        batch = bench_model.batch(batch_size, train=False, seed=batch_size)
        if with_encoder:

            def forward(network: Any = network, batch: Any = batch) -> None:
                with torch.inference_mode():
                    network.forward_batch(batch)

            times[name] = seconds(timed(forward, repeat), clock)
        else:
            network, (batch, tokens) = _forward_on_tokens(bench_model, batch_size)

            def forward_on_tokens(
                network: Any = network, batch: Any = batch, tokens: Any = tokens
            ) -> None:
                _run(network, batch, tokens)

            times[name] = seconds(timed(forward_on_tokens, repeat), clock)
    ratio = times["full"] / times["without_context"]
    return {
        "batch": batch_size,
        "clock": clock,
        "with_image_encoder": with_encoder,
        "full_ms_per_object": 1e3 * times["full"] / batch_size,
        "without_context_ms_per_object": 1e3 * times["without_context"] / batch_size,
        "ratio": ratio if math.isfinite(ratio) else None,
    }
