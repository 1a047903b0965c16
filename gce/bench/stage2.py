"""Stage-2 reconstruction per object (paper §3.2): regress (a, s), decode U = s ⊙ (c + Σ a_d v_d).

Times :meth:`gce.ssr.shape_bank.ShapeBank.reconstruct` of the random bank built at the recipe's
stage sizes (stage 2's PointNet++ on the observed partial cloud, per-category heads, the
decoder) on the observed points the pose network would pass it.
"""

from __future__ import annotations

from typing import Any

import torch

from gce.bench.flops import count_flops
from gce.bench.inference import rates
from gce.bench.machine import synchronize
from gce.bench.model import BenchModel
from gce.bench.timing import seconds, timed


def measure_stage2(
    model: BenchModel, batch_size: int, repeat: int, limit_gflops: float, clock: str = "wall"
) -> dict[str, Any]:
    """Time and count the reconstruction of ``batch_size`` objects.

    Returns:
        ``batch``, the timing, :func:`~gce.bench.inference.rates` and ``reconstruction_points``;
        ``{"skipped": reason}`` when the recipe's prior uses no stage-2 reconstruction.
    """
    bank = model.bank
    prior = model.network.prior
    if bank is None or getattr(prior, "points", None) != "instance":
        reason = "the recipe's prior reads no stage-2 reconstruction"
        return {"batch": batch_size, "skipped": reason}
    batch = model.batch(batch_size, train=False, seed=batch_size)
    observed = batch["points_camera"] - batch["center"][:, None]
    category = batch["category"]

    def run() -> None:
        with torch.inference_mode():
            bank.reconstruct(observed, category)
        synchronize(model.device)

    flops = count_flops(lambda: bank.reconstruct(observed, category), bank)
    t = timed(run, repeat)
    out: dict[str, Any] = {"batch": batch_size, **t, "clock": clock}
    out.update(rates(flops["total"], seconds(t, clock), batch_size, limit_gflops))
    out["reconstruction_points"] = int(bank.num_points)
    return out
