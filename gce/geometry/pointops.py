"""PointNet++ point operations in pure PyTorch: FPS, ball query, grouping, kNN, 3-NN interpolation.

These replace the ``pointnet2._ext`` CUDA extension that AG-Pose (and most category-level pose
code) depends on, on any device, with the semantics of its kernels (AG-Pose
``model/pointnet2/_ext_src/src/{sampling,ball_query,interpolate}_gpu.cu``;
docs/reference-behaviour.md#point-operations):

- farthest point sampling starts at a given index (0 in the kernel), keeps a running minimum of
  squared distances initialised to 1e10 and takes the maximum each step, ties resolved as the
  kernel's thread-parallel reduction resolves them (*FPS tie rule* below,
  docs/reference-behaviour.md#fps-tie-rule);
- ball query keeps, in index order, the first ``nsample`` points with ``d² < r²`` (strict), and
  pads unfilled slots with the first index found (0 if none);
- 3-NN returns the three smallest squared distances in ascending order, earlier indices winning
  ties (the kernel's strict ``<``); interpolation weights are ``1 / (d + 1e-8)`` normalised, from
  distances that carry no gradient.

Squared distances are always evaluated as ``(dx*dx + dy*dy) + dz*dz`` (never the
``|a|² + |b|² - 2ab`` expansion), so the indices are exactly those of the kernels' formula and of
a plain Python loop over the points. One distance table serves a whole PointNet++ level:
:func:`farthest_point_sample_with_sq_dist` returns the squared distances from every sampled
centre to every point, which are exactly the tables :func:`ball_query_from_sq_dist` and the
feature propagation's 3-NN need (the formula is symmetric bit for bit).

FPS tie rule
------------
Among points tied at the largest running minimum, ``furthest_point_sampling_kernel``
(``sampling_gpu.cu``) does not take the lowest index: each of its ``T`` threads (the largest
power of two ``<= N``, at most 512; ``opt_n_threads`` of ``cuda_utils.h``) keeps the first strict
maximum of its points ``k = t, t + T, ...``, and the shared-memory halving (``__update``, strict
``v2 > v1``) keeps the lower slot on ties, so the winner is the point whose slot ``k mod T`` has
the smallest bit-reversed value, then the smallest ``k div T``. Ties happen whenever the
eligible points run out before ``npoint`` samples (small objects under the near-origin exclusion,
clouds with fewer distinct points than samples), and then move every later centre
(docs/reference-behaviour.md#fps-tie-rule). ``tie_rule="kernel"`` (the default) permutes the
points once into that order of precedence and runs the plain argmax loop (``argmax`` returns the
first maximum), so nothing is added per step; the distance table stays in that column order
(:class:`DistanceTable`), which ball query and 3-NN read with the points' own indices as keys.
``tie_rule="lowest_index"`` is the plain argmax on the original order.

Everything is batched and vectorised; the only Python loop is FPS's sequential steps.
"""

from __future__ import annotations

import functools
from typing import Literal, NamedTuple

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "FPS_TIE_RULES",
    "DistanceTable",
    "FpsTieRule",
    "ball_query",
    "ball_query_from_sq_dist",
    "farthest_point_sample",
    "farthest_point_sample_with_sq_dist",
    "farthest_point_sample_with_table",
    "fps_kernel_order",
    "fps_kernel_threads",
    "group_points",
    "interpolate_three",
    "knn",
    "pairwise_sq_dist",
    "smallest_k",
    "three_nn",
    "three_nn_interpolate",
    "three_nn_weights",
]

_FPS_INIT = 1e10
"""Initial running minimum distance of the FPS kernel."""

FpsTieRule = Literal["kernel", "lowest_index"]
"""How FPS picks among points tied at the largest distance (see the module docstring)."""

FPS_TIE_RULES: tuple[str, ...] = ("kernel", "lowest_index")
"""The values of :data:`FpsTieRule`."""

_FPS_MAX_THREADS = 512
"""``TOTAL_THREADS`` of the pointnet2 extension (``cuda_utils.h``)."""

_NEAR_ORIGIN = 1e-3
"""Squared norm at or below which the VoteNet-era FPS kernel ignores a point."""

_INTERP_EPS = 1e-8
"""Added to the 3-NN distances before inversion (PointnetFPModule)."""

_BLOCK = 1 << 17
"""Elements per block of :func:`pairwise_sq_dist`'s temporaries."""


def _check_points(name: str, points: Tensor) -> None:
    if not isinstance(points, Tensor) or points.ndim != 3 or points.shape[-1] != 3:
        shape = tuple(points.shape) if isinstance(points, Tensor) else type(points).__name__
        raise ValueError(f"{name} must be a (B, N, 3) tensor of points, got {shape}")
    if not points.is_floating_point():
        raise ValueError(f"{name} must be floating point, got {points.dtype}")


class DistanceTable(NamedTuple):
    """Squared distances from FPS samples to every point of their cloud.

    Attributes:
        values: ``(B, S, N)``; ``values[b, j, p]`` is the squared distance (kernel formula) from
            sample ``j`` to point ``columns[p]``.
        columns: ``(N,)`` int64 permutation giving each column's point, or ``None`` when the
            columns are the points in index order.
    """

    values: Tensor
    columns: Tensor | None = None

    def dense(self) -> Tensor:
        """The table with its columns in point order (a gather of the whole table if permuted)."""
        if self.columns is None:
            return self.values
        out = torch.empty_like(self.values)
        return out.index_copy_(2, self.columns, self.values)


def _table_parts(sq_dist: Tensor | DistanceTable) -> tuple[Tensor, Tensor | None]:
    if isinstance(sq_dist, DistanceTable):
        return sq_dist.values, sq_dist.columns
    return sq_dist, None


def pairwise_sq_dist(a: Tensor, b: Tensor) -> Tensor:
    """Squared Euclidean distances between two batched point sets, kernel formula.

    Args:
        a: ``(B, S, 3)`` points.
        b: ``(B, N, 3)`` points.

    Returns:
        ``(B, S, N)`` with ``[i, s, n] = (dx*dx + dy*dy) + dz*dz`` for ``a[i, s] - b[i, n]``.
        Not differentiable (computed from detached inputs).
    """
    _check_points("a", a)
    _check_points("b", b)
    if a.shape[0] != b.shape[0]:
        raise ValueError(f"batch sizes differ: {a.shape[0]} and {b.shape[0]}")
    batch, centres, n = a.shape[0], a.shape[1], b.shape[1]
    at = a.detach().transpose(1, 2).unsqueeze(-1)  # (B, 3, S, 1)
    bt = b.detach().transpose(1, 2).unsqueeze(-2)  # (B, 3, 1, N)
    out = at.new_empty(batch, centres, n)
    # Row blocks of about _BLOCK elements keep the temporaries in cache (2x on CPU).
    rows = max(1, _BLOCK // max(1, batch * n))
    tmp = at.new_empty(batch, min(rows, centres), n)
    for start in range(0, centres, rows):
        stop = min(centres, start + rows)
        block, t = out[:, start:stop], tmp[:, : stop - start]
        torch.sub(at[:, 0, start:stop], bt[:, 0], out=block).square_()
        torch.sub(at[:, 1, start:stop], bt[:, 1], out=t).square_()
        block.add_(t)
        torch.sub(at[:, 2, start:stop], bt[:, 2], out=t).square_()
        block.add_(t)
    return out


def smallest_k(values: Tensor, k: int, dim: int = -1) -> tuple[Tensor, Tensor]:
    """The ``k`` smallest entries along ``dim``, ascending, ties going to the lower index.

    This is the order of the kernels' insertion with strict ``<``. ``topk`` does the work; it
    takes ``k + 1`` so that a tie at the selection's boundary is visible, and when any equal
    values could make ``topk``'s unspecified tie order matter (e.g. duplicate points) the
    affected rows are redone with a stable sort.

    Args:
        values: Tensor with ``N`` candidates along ``dim``.
        k: How many to keep, ``1 <= k <= N``.
        dim: The candidates' dimension.

    Returns:
        ``(values, indices int64)``, both with size ``k`` along ``dim``.
    """
    n = values.shape[dim]
    if not 1 <= k <= n:
        raise ValueError(f"k must be in [1, {n}] for {n} candidates, got {k}")
    best, index = values.topk(min(k + 1, n), dim=dim, largest=False, sorted=True)
    if best.shape[dim] > 1:
        ambiguous = (
            best.narrow(dim, 1, best.shape[dim] - 1) == best.narrow(dim, 0, best.shape[dim] - 1)
        ).any(dim)
        if bool(ambiguous.any()):
            best, index = best.movedim(dim, -1).clone(), index.movedim(dim, -1).clone()
            rows = ambiguous.nonzero(as_tuple=True)
            exact, exact_index = torch.sort(values.movedim(dim, -1)[rows], dim=-1, stable=True)
            best[rows] = exact[..., : best.shape[-1]]
            index[rows] = exact_index[..., : best.shape[-1]]
            best, index = best.movedim(-1, dim), index.movedim(-1, dim)
    return best.narrow(dim, 0, k), index.narrow(dim, 0, k)


def fps_kernel_threads(n: int) -> int:
    """Threads of the CUDA FPS block for ``n`` points: ``opt_n_threads`` of ``cuda_utils.h``.

    The kernel computes ``1 << int(log(n) / log(2))`` in double precision and caps it at 512;
    that is the largest power of two ``<= n`` (the tests check the double-precision formula for
    every ``n`` below 4096; above 1023 both are capped), which is what this returns.
    """
    if n < 1:
        raise ValueError(f"a cloud needs at least one point, got {n}")
    return min(1 << (n.bit_length() - 1), _FPS_MAX_THREADS)


@functools.lru_cache(maxsize=64)
def _kernel_order(n: int, device: str) -> tuple[Tensor, Tensor]:
    threads = fps_kernel_threads(n)
    bits = threads.bit_length() - 1
    k = torch.arange(n, dtype=torch.long)
    slot, rank = k % threads, k // threads
    reversed_slot = torch.zeros_like(slot)
    for bit in range(bits):
        reversed_slot |= ((slot >> bit) & 1) << (bits - 1 - bit)
    key = reversed_slot * (-(-n // threads)) + rank  # unique: rank < ceil(n / threads)
    order = torch.argsort(key)
    return order.to(device), torch.argsort(order).to(device)


def fps_kernel_order(n: int, device: torch.device | str | None = None) -> Tensor:
    """The points' order of precedence in the CUDA FPS kernel's tie-breaking.

    Among points tied at the maximum the kernel picks the one that comes first in this order:
    smallest bit-reversed thread slot ``k mod T``, then smallest ``k div T``, with
    ``T = fps_kernel_threads(n)`` (module docstring, *FPS tie rule*).

    Args:
        n: Points per cloud.
        device: Device of the result (CPU if ``None``).

    Returns:
        ``(n,)`` int64 permutation: ``order[p]`` is the index of the point of precedence ``p``.
    """
    return _kernel_order(n, str(torch.device("cpu" if device is None else device)))[0]


@torch.no_grad()
def _fps(
    xyz: Tensor,
    npoint: int,
    start_index: int,
    exclude_near_origin: bool,
    keep_sq_dist: bool,
    tie_rule: str,
) -> tuple[Tensor, DistanceTable | None]:
    _check_points("xyz", xyz)
    batch, n, _ = xyz.shape
    if not 1 <= npoint <= n:
        raise ValueError(f"npoint must be in [1, {n}] for clouds of {n} points, got {npoint}")
    if not 0 <= start_index < n:
        raise ValueError(f"start_index must be in [0, {n}), got {start_index}")
    if tie_rule not in FPS_TIE_RULES:
        raise ValueError(f"tie_rule must be one of {FPS_TIE_RULES}, got {tie_rule!r}")
    xt = xyz.detach().transpose(1, 2)  # (B, 3, N): rows x, y, z
    order = None
    if tie_rule == "kernel" and n > 1:
        # Points in the kernel's order of precedence: argmax's first maximum is the kernel's.
        order = _kernel_order(n, str(xt.device))[0]
        xt = xt.index_select(2, order)
        start_index = int(_kernel_order(n, "cpu")[1][start_index])  # no device sync
    xt = xt.contiguous()
    running = torch.full((batch, 1, n), _FPS_INIT, dtype=xt.dtype, device=xt.device)
    if exclude_near_origin:
        sq = xt * xt
        magnitude = sq[:, 0:1] + sq[:, 1:2] + sq[:, 2:3]
        # The kernel compares the float norm with the double literal 1e-3.
        # -1 stays below every real distance: such points are never updated nor picked, and if
        # all are excluded every pick is point 0 (first in both orders), as in the kernel.
        running.masked_fill_(magnitude.double() <= _NEAR_ORIGIN, -1.0)
    sq_dist = xt.new_empty(batch, npoint, n) if keep_sq_dist else None
    on_cpu32 = xt.device.type == "cpu" and xt.dtype == torch.float32
    loop = _fps_steps_numpy if on_cpu32 else _fps_steps_torch
    idx = loop(xt, running, npoint, start_index, sq_dist)
    if order is not None:
        idx = order[idx]
    return idx, None if sq_dist is None else DistanceTable(sq_dist, order)


def _fps_steps_torch(
    xt: Tensor, running: Tensor, npoint: int, start_index: int, sq_dist: Tensor | None
) -> Tensor:
    """The FPS loop of :func:`_fps` in torch operators, on any device (see the NumPy loop)."""
    batch, _, n = xt.shape
    diff = torch.empty_like(xt)
    d = xt.new_empty(batch, 1, n)
    last = torch.full((batch, 1, 1), start_index, dtype=torch.long, device=xt.device)
    picks = [last]
    steps = npoint if sq_dist is not None else npoint - 1
    for j in range(steps):
        centre = torch.take_along_dim(xt, last, dim=2)  # (B, 3, 1)
        torch.sub(xt, centre, out=diff).square_()
        if sq_dist is not None:
            d = sq_dist[:, j : j + 1]
        torch.add(diff[:, 0:1], diff[:, 1:2], out=d).add_(diff[:, 2:3])
        if j == npoint - 1:
            break
        torch.minimum(running, d, out=running)
        last = running.argmax(dim=2, keepdim=True)
        picks.append(last)
    return torch.cat(picks, dim=1).view(batch, npoint)


def _fps_steps_numpy(
    xt: Tensor, running: Tensor, npoint: int, start_index: int, sq_dist: Tensor | None
) -> Tensor:
    """The FPS loop of :func:`_fps` on CPU float32 tensors, in NumPy.

    The same float32 operations in the same order (``(dx² + dy²) + dz²``, running minimum,
    first maximum), so the picks and the table are bitwise those of the torch loop; a NumPy call
    on a (B, N) array costs about a fifth of a torch operator's dispatch, and FPS is ~7 such
    operations per sample, sequentially (docs/performance.md#fps-on-the-cpu).

    Args:
        xt: ``(B, 3, N)`` contiguous points (already in the tie rule's column order).
        running: ``(B, 1, N)`` initial running minima (-1 marks excluded points); consumed.
        npoint: Samples to pick.
        start_index: Column of the first pick.
        sq_dist: ``(B, npoint, N)`` table to fill, or ``None``.

    Returns:
        ``(B, npoint)`` int64 picked columns.
    """
    x = xt.numpy()
    batch, _, n = x.shape
    rows = np.arange(batch)
    best = running.numpy()[:, 0]  # (B, N) view; updated in place
    table = None if sq_dist is None else sq_dist.numpy()
    diff = np.empty((batch, 3, n), dtype=np.float32)
    d = np.empty((batch, n), dtype=np.float32)
    picks = np.empty((batch, npoint), dtype=np.int64)
    last = np.full(batch, start_index, dtype=np.int64)
    picks[:, 0] = last
    steps = npoint if table is not None else npoint - 1
    for j in range(steps):
        np.subtract(x, x[rows, :, last][:, :, None], out=diff)
        np.square(diff, out=diff)
        out = d if table is None else table[:, j]
        np.add(diff[:, 0], diff[:, 1], out=out)
        np.add(out, diff[:, 2], out=out)
        if j == npoint - 1:
            break
        np.minimum(best, out, out=best)
        last = best.argmax(axis=1)
        picks[:, j + 1] = last
    return torch.from_numpy(picks)


def farthest_point_sample(
    xyz: Tensor,
    npoint: int,
    start_index: int = 0,
    exclude_near_origin: bool = False,
    tie_rule: FpsTieRule = "kernel",
) -> Tensor:
    """Farthest point sampling with the semantics of the pointnet2 CUDA kernel.

    Starts at ``start_index``; each step updates every point's squared distance to the sampled
    set (initialised to 1e10) with its distance to the last pick and picks the maximum. Ties
    among points at the maximum distance go as in the kernel's reduction (``tie_rule="kernel"``,
    the default: smallest bit-reversed thread slot, see the module docstring) or to the lowest
    index (``"lowest_index"``). They occur with duplicate points and whenever the eligible
    points run out before ``npoint`` samples (then every further pick is a tie at distance 0).

    ``exclude_near_origin`` reproduces a VoteNet-era padding test in the kernel that AG-Pose
    inherits (``if (mag <= 1e-3) continue;`` before the distance update): points with
    ``x² + y² + z² <= 1e-3`` (within ≈3.16 cm of the origin) are never updated and never picked
    (the start index excepted; if none is eligible, every pick is index 0). It is **off by
    default because it is a bug for centred clouds**: AG-Pose centres each object on its
    centroid, so the points nearest the centre are never centres of any set-abstraction level —
    for a 3 cm hemisphere ≈85% of the surface. Turn it on only to reuse official AG-Pose
    checkpoints bit-faithfully.

    Args:
        xyz: ``(B, N, 3)`` points.
        npoint: Number of samples, ``1 <= npoint <= N``.
        start_index: Index of the first sample (the kernel uses 0).
        exclude_near_origin: AG-Pose kernel compatibility, see above.
        tie_rule: ``"kernel"`` or ``"lowest_index"``, see above.

    Returns:
        ``(B, npoint)`` int64 indices into ``N``. Not differentiable.
    """
    return _fps(xyz, npoint, start_index, exclude_near_origin, False, tie_rule)[0]


def farthest_point_sample_with_table(
    xyz: Tensor,
    npoint: int,
    start_index: int = 0,
    exclude_near_origin: bool = False,
    tie_rule: FpsTieRule = "kernel",
) -> tuple[Tensor, DistanceTable]:
    """:func:`farthest_point_sample` that also returns the distances it computed, as computed.

    Returns:
        ``(indices (B, npoint) int64, table)``: ``table.values[b, j]`` holds the squared distances
        from the ``j``-th sample to every point, in the column order ``table.columns`` (the
        kernel's order of precedence under ``tie_rule="kernel"``). :func:`ball_query_from_sq_dist`
        and :func:`three_nn` take the table as it is.
    """
    idx, table = _fps(xyz, npoint, start_index, exclude_near_origin, True, tie_rule)
    assert table is not None
    return idx, table


def farthest_point_sample_with_sq_dist(
    xyz: Tensor,
    npoint: int,
    start_index: int = 0,
    exclude_near_origin: bool = False,
    tie_rule: FpsTieRule = "kernel",
) -> tuple[Tensor, Tensor]:
    """:func:`farthest_point_sample` that also returns the distances it computed.

    Under ``tie_rule="kernel"`` this gathers the table into point order;
    :func:`farthest_point_sample_with_table` avoids that.

    Returns:
        ``(indices (B, npoint) int64, sq_dist (B, npoint, N))`` where ``sq_dist[b, j]`` holds the
        squared distances from the ``j``-th sample to every point, equal bit for bit to
        ``pairwise_sq_dist(samples, xyz)``: the input of :func:`ball_query_from_sq_dist`, and
        transposed, of the feature-propagation 3-NN.
    """
    idx, table = farthest_point_sample_with_table(
        xyz, npoint, start_index, exclude_near_origin, tie_rule
    )
    return idx, table.dense()


def ball_query_from_sq_dist(radius: float, nsample: int, sq_dist: Tensor | DistanceTable) -> Tensor:
    """Ball query on precomputed squared distances (see :func:`ball_query`).

    Args:
        radius: Ball radius (squared in float32, as the kernel does).
        nsample: Neighbours per centre.
        sq_dist: ``(B, S, N)`` squared distances from centres to points, or a
            :class:`DistanceTable` (columns in any order; indices are the points' own).

    Returns:
        ``(B, S, nsample)`` int64 indices.
    """
    values, columns = _table_parts(sq_dist)
    if nsample < 1:
        raise ValueError(f"nsample must be >= 1, got {nsample}")
    if radius <= 0:
        raise ValueError(f"radius must be > 0, got {radius}")
    if values.ndim != 3:
        raise ValueError(f"sq_dist must be (B, S, N), got {tuple(values.shape)}")
    batch, centres, n = values.shape
    radius2 = torch.tensor(radius, dtype=torch.float32, device=values.device).square()
    inside = (values < radius2).view(batch * centres, n)
    # The sparse path costs in proportion to the points inside; estimate them on a few rows.
    probe = inside[:: max(1, inside.shape[0] // 256)]
    per_row = int(probe.count_nonzero()) / max(1, probe.shape[0])
    if per_row <= 2 * nsample:
        idx = _first_inside_sparse(inside, nsample, columns)
    else:
        idx = _first_inside_dense(inside, nsample, columns)
    return idx.view(batch, centres, nsample)


def _first_inside_sparse(inside: Tensor, nsample: int, columns: Tensor | None) -> Tensor:
    """First ``nsample`` points inside per row via ``nonzero`` (row-major, so in index order)."""
    rows_total, n = inside.shape
    rows, cols = inside.nonzero(as_tuple=True)
    if columns is not None:
        # Permuted columns: back to point indices, then into (row, index) order.
        key = torch.sort(rows * n + columns[cols]).values
        rows, cols = key // n, key % n
    per_row = torch.bincount(rows, minlength=rows_total)
    row_start = per_row.cumsum(0).sub_(per_row)
    rank = torch.arange(rows.numel(), device=inside.device).sub_(row_start[rows])
    # Ranks past nsample all land in a spare last column, which is dropped.
    slot = rows * (nsample + 1) + rank.clamp_(max=nsample)
    idx = torch.full((rows_total, nsample + 1), -1, dtype=torch.long, device=inside.device)
    idx.view(-1).scatter_(0, slot, cols)
    idx = idx[:, :nsample]
    first = idx[:, :1].clamp(min=0)  # no point inside: 0, as the kernel's zero-initialised output
    return torch.where(idx < 0, first, idx)


def _first_inside_dense(inside: Tensor, nsample: int, columns: Tensor | None) -> Tensor:
    """First ``nsample`` points inside per row via ``topk`` on index keys."""
    n = inside.shape[-1]
    if columns is None:
        order = torch.arange(n, dtype=torch.int32, device=inside.device)
    else:
        order = columns.to(torch.int32)
    # Inside points keep their index as key, others get n: the smallest keys are the first
    # points inside, in index order (the keys are unique, so topk's tie order is irrelevant).
    key = torch.where(inside, order, n)
    first = key.topk(min(nsample, n), dim=-1, largest=False, sorted=True).values
    found = first[:, :1]
    found = torch.where(found == n, 0, found)
    idx = torch.where(first == n, found, first)
    if nsample > n:
        idx = torch.cat([idx, found.expand(-1, nsample - n)], dim=-1)
    return idx.long()


def ball_query(radius: float, nsample: int, xyz: Tensor, new_xyz: Tensor) -> Tensor:
    """Neighbours within ``radius`` of each centre, with the pointnet2 kernel's semantics.

    Scans the points in index order and keeps the first ``nsample`` with ``d² < r²`` (strict);
    unfilled slots repeat the first index found (0 if none was found).

    Args:
        radius: Ball radius.
        nsample: Neighbours per centre.
        xyz: ``(B, N, 3)`` points.
        new_xyz: ``(B, S, 3)`` centres.

    Returns:
        ``(B, S, nsample)`` int64 indices into ``N``. Not differentiable.
    """
    with torch.no_grad():
        return ball_query_from_sq_dist(radius, nsample, pairwise_sq_dist(new_xyz, xyz))


def group_points(features: Tensor, idx: Tensor) -> Tensor:
    """Gather per-point features by batched indices (pointnet2 ``grouping_operation``).

    Differentiable with respect to ``features`` (the backward scatter-adds).

    Args:
        features: ``(B, N, C)``.
        idx: ``(B, ...)`` int64 indices into ``N``, e.g. ``(B, S)`` or ``(B, S, k)``.

    Returns:
        ``(B, ..., C)``.
    """
    if features.ndim != 3:
        raise ValueError(f"features must be (B, N, C), got {tuple(features.shape)}")
    batch, n, channels = features.shape
    if idx.shape[0] != batch:
        raise ValueError(f"idx batch {idx.shape[0]} does not match features batch {batch}")
    offset = torch.arange(batch, device=idx.device).mul_(n).view(batch, *([1] * (idx.ndim - 1)))
    flat = (idx + offset).reshape(-1)
    gathered = features.reshape(batch * n, channels).index_select(0, flat)
    return gathered.view(*idx.shape, channels)


def knn(query: Tensor, reference: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """The ``k`` nearest reference points of each query point.

    Args:
        query: ``(B, S, 3)``.
        reference: ``(B, N, 3)``.
        k: Neighbours, ``1 <= k <= N``.

    Returns:
        ``(dist (B, S, k), idx (B, S, k) int64)``: Euclidean distances (not squared) in
        ascending order, ties going to the lower index. Neither carries gradient; gather the
        points with ``idx`` to differentiate distances.
    """
    with torch.no_grad():
        sq, idx = smallest_k(pairwise_sq_dist(query, reference), k)
        return sq.sqrt_(), idx


def three_nn(
    unknown: Tensor, known: Tensor, sq_dist: Tensor | DistanceTable | None = None
) -> tuple[Tensor, Tensor]:
    """The three nearest known points of each unknown point (pointnet2 ``three_nn``).

    Args:
        unknown: ``(B, n, 3)``.
        known: ``(B, m, 3)``, ``m >= 3``.
        sq_dist: Optional precomputed ``(B, m, n)`` squared distances from each known to each
            unknown point (kernel formula), e.g. the table of
            :func:`farthest_point_sample_with_sq_dist` when ``known`` are samples of ``unknown``,
            or the :class:`DistanceTable` of :func:`farthest_point_sample_with_table` (its
            columns are the unknown points, in any order).

    Returns:
        ``(dist (B, n, 3), idx (B, n, 3) int64)``: Euclidean distances, ascending, earlier
        indices winning ties. No gradient.
    """
    _check_points("unknown", unknown)
    _check_points("known", known)
    batch, n, m = unknown.shape[0], unknown.shape[1], known.shape[1]
    if m < 3:
        raise ValueError(f"three_nn needs at least 3 known points, got {m}")
    with torch.no_grad():
        if sq_dist is None:
            sq, idx = smallest_k(pairwise_sq_dist(unknown, known), 3)
        else:
            values, columns = _table_parts(sq_dist)
            if tuple(values.shape) != (batch, m, n):
                raise ValueError(
                    f"sq_dist must be (B, m, n) = {(batch, m, n)}, got {tuple(values.shape)}"
                )
            sq, idx = smallest_k(values, 3, dim=1)
            sq, idx = sq.transpose(1, 2), idx.transpose(1, 2)
            if columns is not None:  # rows back to the unknown points' order (3 per point)
                sq = torch.empty_like(sq).index_copy_(1, columns, sq)
                idx = torch.empty_like(idx).index_copy_(1, columns, idx)
        return sq.sqrt(), idx


def three_nn_interpolate(
    unknown: Tensor,
    known: Tensor,
    known_features: Tensor,
    sq_dist: Tensor | DistanceTable | None = None,
) -> Tensor:
    """Inverse-distance interpolation from the 3 nearest known points (PointnetFPModule).

    ``w_i = (1 / (d_i + 1e-8)) / Σ_j 1 / (d_j + 1e-8)`` with ``d`` the Euclidean 3-NN
    distances, computed without gradient as in the kernels; the result is differentiable with
    respect to ``known_features`` only.

    Args:
        unknown: ``(B, n, 3)`` points to interpolate at.
        known: ``(B, m, 3)`` points carrying features, ``m >= 3``.
        known_features: ``(B, m, C)``.
        sq_dist: Optional precomputed ``(B, m, n)`` squared distances or
            :class:`DistanceTable` (see :func:`three_nn`).

    Returns:
        ``(B, n, C)``.
    """
    if known_features.ndim != 3 or known_features.shape[:2] != known.shape[:2]:
        raise ValueError(
            f"known_features must be (B, m, C) with (B, m) = {tuple(known.shape[:2])}, got "
            f"{tuple(known_features.shape)}"
        )
    weight, idx = three_nn_weights(unknown, known, sq_dist)
    return interpolate_three(known_features, weight, idx)


def three_nn_weights(
    unknown: Tensor, known: Tensor, sq_dist: Tensor | DistanceTable | None = None
) -> tuple[Tensor, Tensor]:
    """The 3-NN inverse-distance weights and indices of :func:`three_nn_interpolate`.

    They depend on the points only, so a sampling made once per cloud can keep them
    (:class:`gce.models.encoders.sampling.LevelSamples`) for every encoder reading that cloud.

    Args:
        unknown: ``(B, n, 3)`` points to interpolate at.
        known: ``(B, m, 3)`` points carrying features, ``m >= 3``.
        sq_dist: Optional precomputed table (see :func:`three_nn`).

    Returns:
        ``(weight (B, n, 3) float32, idx (B, n, 3) int64)``, no gradient.
    """
    dist, idx = three_nn(unknown, known, sq_dist)
    recip = 1.0 / (dist + _INTERP_EPS)
    return recip / recip.sum(dim=-1, keepdim=True), idx


def interpolate_three(known_features: Tensor, weight: Tensor, idx: Tensor) -> Tensor:
    """``Σ_i weight_i · known_features[idx_i]`` over the 3 neighbours: ``(B, n, C)``.

    Args:
        known_features: ``(B, m, C)``.
        weight: ``(B, n, 3)`` from :func:`three_nn_weights`.
        idx: ``(B, n, 3)`` from :func:`three_nn_weights`.
    """
    if known_features.ndim != 3 or known_features.shape[0] != idx.shape[0]:
        raise ValueError(
            f"known_features must be (B, m, C) with B = {idx.shape[0]}, got "
            f"{tuple(known_features.shape)}"
        )
    gathered = group_points(known_features, idx)  # (B, n, 3, C)
    w = weight.to(known_features.dtype).unsqueeze(-1)
    out = gathered[:, :, 0] * w[:, :, 0]
    out = torch.addcmul(out, gathered[:, :, 1], w[:, :, 1])
    return torch.addcmul(out, gathered[:, :, 2], w[:, :, 2])
