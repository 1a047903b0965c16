"""Chamfer distances between point clouds: nearest neighbours, chunked to bound memory.

- :func:`chamfer_distance`: the **squared, two-way, mean** chamfer distance of the deep linear
  shape model's loss (docs/reference-behaviour.md#chamfer-distance) and of the paper's
  reconstruction metric (appendix,
  "Evaluation on Instance Reconstruction"):
  ``mean_{p∈x} min_{q∈y} ‖p−q‖² + mean_{q∈y} min_{p∈x} ‖p−q‖²`` (no ½, no square root).
- :func:`one_sided_chamfer`: the **unsquared, one-directional** mean distance the pose losses
  use (paper eqs. 2 and 15): ``mean_{x∈source} min_{y∈target} ‖x−y‖₂``, with optional masks
  for the object-aware variant (eq. 1).
- :func:`nearest_neighbor`: per-point squared distance and index of the nearest target point.

All functions take batched clouds ``(B, N, 3)`` (an unbatched ``(N, 3)`` pair is accepted and
gives unbatched results), are differentiable (the gradient of a minimum is the gradient of the
distance to the selected neighbour) and process the source points in chunks, so the ``(B, chunk,
M)`` distance block stays under ``max_elements`` entries on CPU.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["chamfer_distance", "nearest_neighbor", "one_sided_chamfer"]

DEFAULT_MAX_ELEMENTS = 1 << 24
"""Entries of one ``(B, chunk, M)`` distance block (64 MiB in float32)."""


def _batched(source: Tensor, target: Tensor) -> tuple[Tensor, Tensor, bool]:
    if source.dim() != target.dim() or source.dim() not in (2, 3):
        raise ValueError(
            f"point clouds must both be (N, 3) or (B, N, 3); got {tuple(source.shape)} and "
            f"{tuple(target.shape)}"
        )
    unbatched = source.dim() == 2
    if unbatched:
        source, target = source.unsqueeze(0), target.unsqueeze(0)
    if source.shape[0] != target.shape[0] or source.shape[-1] != target.shape[-1]:
        raise ValueError(
            f"batch sizes or point dimensions differ: {tuple(source.shape)} vs "
            f"{tuple(target.shape)}"
        )
    return source, target, unbatched


def nearest_neighbor(
    source: Tensor,
    target: Tensor,
    target_mask: Tensor | None = None,
    max_elements: int = DEFAULT_MAX_ELEMENTS,
) -> tuple[Tensor, Tensor]:
    """Squared distance and index of each source point's nearest target point.

    The search runs without gradient on an expanded ``‖x‖² − 2x·y + ‖y‖²`` block per chunk;
    the returned distance is then recomputed exactly as ``‖x − y_nn‖²``, so it is never
    negative and its gradient reaches both clouds.

    Args:
        source: ``(B, N, 3)`` or ``(N, 3)`` query points.
        target: ``(B, M, 3)`` or ``(M, 3)`` points searched.
        target_mask: Optional ``(B, M)`` bool, ``True`` for target points that may be chosen.
            A sample without any valid target gets distance ``inf`` and index 0.
        max_elements: Upper bound on the entries of one ``(B, chunk, M)`` distance block.

    Returns:
        ``(squared_distance (B, N), index (B, N) int64)`` (unbatched inputs drop ``B``).
    """
    source, target, unbatched = _batched(source, target)
    b, n, _ = source.shape
    m = target.shape[1]
    if m == 0:
        raise ValueError("the target cloud has no points")
    chunk = max(1, min(n, max_elements // max(1, b * m)))
    indices = []
    with torch.no_grad():
        target_sq = (target * target).sum(-1)  # (B, M)
        if target_mask is not None:
            target_sq = target_sq.masked_fill(~target_mask, float("inf"))
        for start in range(0, n, chunk):
            part = source[:, start : start + chunk]
            block = torch.baddbmm(target_sq.unsqueeze(1), part, target.transpose(1, 2), alpha=-2)
            indices.append(block.argmin(-1))
    index = torch.cat(indices, dim=1) if indices else source.new_zeros(b, 0, dtype=torch.int64)
    distance = _gather_sq(source, target, index)
    if target_mask is not None:
        empty = ~target_mask.any(dim=1, keepdim=True)
        distance = distance.masked_fill(empty, float("inf"))
    if unbatched:
        return distance[0], index[0]
    return distance, index


def _two_way_indices(x: Tensor, y: Tensor, max_elements: int) -> tuple[Tensor, Tensor]:
    """Nearest-neighbour indices x→y ``(B, N)`` and y→x ``(B, M)`` from one pass of blocks."""
    b, n, _ = x.shape
    m = y.shape[1]
    chunk = max(1, min(n, max_elements // max(1, b * m)))
    forward = []
    best = x.new_full((b, m), float("inf"))
    backward = torch.zeros(b, m, dtype=torch.int64, device=x.device)
    with torch.no_grad():
        # one bmm gives the full ‖x‖² − 2x·y + ‖y‖² block: [−2x, ‖x‖², 1] · [y, 1, ‖y‖²]ᵀ
        x_aug = torch.cat([-2 * x, (x * x).sum(-1, keepdim=True), torch.ones_like(x[..., :1])], -1)
        y_aug = torch.cat([y, torch.ones_like(y[..., :1]), (y * y).sum(-1, keepdim=True)], -1)
        y_aug = y_aug.transpose(1, 2)
        for start in range(0, n, chunk):
            block = torch.bmm(x_aug[:, start : start + chunk], y_aug)
            forward.append(block.argmin(-1))
            values, rows = block.min(1)
            better = values < best
            best = torch.where(better, values, best)
            backward = torch.where(better, rows + start, backward)
    return torch.cat(forward, dim=1), backward


def _gather_sq(source: Tensor, target: Tensor, index: Tensor) -> Tensor:
    nearest = torch.gather(target, 1, index.unsqueeze(-1).expand(-1, -1, target.shape[-1]))
    return ((source - nearest) ** 2).sum(-1)


def _masked_mean(values: Tensor, mask: Tensor | None) -> Tensor:
    if mask is None:
        return values.mean(-1)
    weights = mask.to(values.dtype)
    total = torch.where(mask, values, torch.zeros_like(values)).sum(-1)
    return total / weights.sum(-1).clamp_min(1.0)


def chamfer_distance(
    x: Tensor,
    y: Tensor,
    reduction: str = "mean",
    max_elements: int = DEFAULT_MAX_ELEMENTS,
) -> Tensor:
    """Squared two-way mean chamfer distance (paper appendix, CD metric).

    See docs/reference-behaviour.md#chamfer-distance.

    ``CD(x, y) = mean_{p∈x} min_{q∈y} ‖p−q‖² + mean_{q∈y} min_{p∈x} ‖p−q‖²``. Symmetric, zero
    for identical sets, invariant to the order of the points.

    Args:
        x: ``(B, N, 3)`` or ``(N, 3)``.
        y: ``(B, M, 3)`` or ``(M, 3)``.
        reduction: ``"mean"`` (over the batch, a scalar), ``"sum"`` or ``"none"`` (``(B,)``).
        max_elements: Chunking bound, see :func:`nearest_neighbor`.

    Returns:
        The chamfer distance per the reduction (a scalar for unbatched inputs).
    """
    xb, yb, unbatched = _batched(x, y)
    if xb.shape[1] == 0 or yb.shape[1] == 0:
        raise ValueError("chamfer distance of an empty point cloud")
    forward, backward = _two_way_indices(xb, yb, max_elements)
    per_sample = _gather_sq(xb, yb, forward).mean(-1) + _gather_sq(yb, xb, backward).mean(-1)
    if unbatched:
        return per_sample[0]
    return _reduce(per_sample, reduction)


def one_sided_chamfer(
    source: Tensor,
    target: Tensor,
    source_mask: Tensor | None = None,
    target_mask: Tensor | None = None,
    squared: bool = False,
    reduction: str = "mean",
    eps: float = 1e-12,
    max_elements: int = DEFAULT_MAX_ELEMENTS,
) -> Tensor:
    """Mean over source points of the distance to the nearest target point (paper eqs. 2, 15).

    Args:
        source: ``(B, N, 3)`` or ``(N, 3)`` points whose distances are averaged.
        target: ``(B, M, 3)`` or ``(M, 3)`` points searched.
        source_mask: Optional ``(B, N)`` bool; only ``True`` points enter the mean (a sample
            without any gives 0).
        target_mask: Optional ``(B, M)`` bool; only ``True`` points may be nearest
            (the object-aware filtering of eq. 1 passes the inlier mask here).
        squared: Average squared distances instead of Euclidean ones.
        reduction: ``"mean"`` over the batch, ``"sum"`` or ``"none"`` (``(B,)``).
        eps: Floor under the squared distance before the square root, so the gradient of a
            point lying on the target stays finite (it is zero there).
        max_elements: Chunking bound, see :func:`nearest_neighbor`.

    Returns:
        The distance per the reduction (a scalar for unbatched inputs).
    """
    sb, tb, unbatched = _batched(source, target)
    distance, _ = nearest_neighbor(sb, tb, target_mask=target_mask, max_elements=max_elements)
    if not squared:
        distance = distance.clamp_min(eps).sqrt()
    per_sample = _masked_mean(distance, source_mask)
    if unbatched:
        return per_sample[0]
    return _reduce(per_sample, reduction)


def _reduce(per_sample: Tensor, reduction: str) -> Tensor:
    if reduction == "none":
        return per_sample
    if reduction == "mean":
        return per_sample.mean()
    if reduction == "sum":
        return per_sample.sum()
    raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}")
