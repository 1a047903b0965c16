"""Pose inference per object, with and without the image encoder.

"Without the image encoder" runs the network on the encoder's tokens computed beforehand
(as when the frozen DINOv2 runs elsewhere or its tokens are cached): everything the pose
network itself computes, including the prior's stage-2 reconstruction and the fusion. Times
are of ``forward`` under ``inference_mode`` in eval mode; FLOPs are counted on the same call.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import torch

from gce.bench.flops import count_flops
from gce.bench.machine import synchronize
from gce.bench.model import BenchModel
from gce.bench.timing import seconds, timed


@contextlib.contextmanager
def cached_image_tokens(network: Any, tokens: torch.Tensor) -> Iterator[None]:
    """Make ``network.image_tokens`` return ``tokens`` (the encoder does not run)."""
    network.image_tokens = lambda image: tokens
    try:
        yield
    finally:
        del network.image_tokens


def rates(flops: int, seconds: float, batch: int, limit_gflops: float) -> dict[str, float]:
    """Per-object time and FLOPs, achieved GFLOP/s and its ratio to the FLOP limit."""
    achieved = flops / seconds / 1e9
    return {
        "ms_per_object": 1e3 * seconds / batch,
        "objects_per_s": batch / seconds,
        "gflop_per_object": flops / batch / 1e9,
        "achieved_gflops": achieved,
        "flop_limited_ms_per_object": 1e3 * flops / batch / (limit_gflops * 1e9),
        "ratio_to_limit": achieved / limit_gflops,
    }


def measure_inference(
    model: BenchModel,
    batch_size: int,
    with_encoder: bool,
    repeat: int,
    limit_gflops: float,
    clock: str = "wall",
) -> dict[str, Any]:
    """Time and count one forward pass at ``batch_size``.

    Returns:
        ``batch``, ``with_image_encoder``, the timing (``median_s``, ``min_s``, ...), the rates of
        :func:`rates` from the median run on ``clock``, ``ratio_to_limit_best_run`` and
        ``flops_by_module``.
    """
    network = model.network.eval()
    batch = model.batch(batch_size, train=False, seed=batch_size)
    image = batch[network.image_encoder.input_key]
    with contextlib.ExitStack() as stack:
        if not with_encoder:
            with torch.inference_mode():
                tokens = network.image_tokens(image).clone()
            stack.enter_context(cached_image_tokens(network, tokens))

        def forward() -> None:
            with torch.inference_mode():
                network.forward_batch(batch)
            synchronize(model.device)

        flops = count_flops(lambda: network.forward_batch(batch), network)
        t = timed(forward, repeat)
    out: dict[str, Any] = {"batch": batch_size, "with_image_encoder": with_encoder, **t}
    out["clock"] = clock
    out.update(rates(flops["total"], seconds(t, clock), batch_size, limit_gflops))
    best = seconds(t, clock, best=True)
    out["ratio_to_limit_best_run"] = flops["total"] / best / 1e9 / limit_gflops
    out["flops_by_module"] = flops["by_module"]
    return out
