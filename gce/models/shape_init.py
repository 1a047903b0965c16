"""Prototype initialisation of the deep linear shape model (paper appendix).

The paper initialises each prototype c^k "using the K-Means++ algorithm". With one prototype
per category, shape-level k-means++ (Loiseau's ``kmeans++`` sampler) degenerates to one random
training shape, so gce reads it as **point-level k-means++ over the pooled training points of
the category, giving I centres** (:func:`kmeans_pp_prototype`: k-means++ seeding, then a few
Lloyd iterations). Options: the chamfer medoid of the training shapes
(:func:`medoid_prototype`) and a seeded random training shape (:func:`random_prototype`).

All are seeded and vectorised. The k-means++ result does not depend on the order of the
instances or of their points: the pooled points are first put in lexicographic order.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from gce.errors import DataError
from gce.geometry.chamfer import chamfer_distance, nearest_neighbor

__all__ = [
    "PROTOTYPE_INITS",
    "init_prototype",
    "kmeans_pp_prototype",
    "medoid_prototype",
    "random_prototype",
]

PROTOTYPE_INITS = ("kmeans++", "medoid", "random")


def _lexicographic(points: Tensor) -> Tensor:
    """``points`` sorted by x, then y, then z (stable sorts from the last key)."""
    order = torch.arange(points.shape[0])
    for axis in (2, 1, 0):
        order = order[torch.sort(points[order, axis], stable=True).indices]
    return points[order]


def kmeans_pp_prototype(
    points: Tensor, num_points: int, seed: int = 0, iterations: int = 5
) -> Tensor:
    """I k-means centres of a pooled point set: k-means++ seeding + Lloyd iterations.

    Seeding draws the first centre uniformly, then each next one with probability
    proportional to the squared distance to the nearest chosen centre (Arthur and
    Vassilvitskii, 2007). Lloyd iterations move every centre to the mean of its points; a
    centre without points stays where it is.

    Args:
        points: ``(P, 3)`` the category's pooled training points.
        num_points: I, the number of centres.
        seed: Seed of the random draws.
        iterations: Lloyd iterations after seeding.

    Returns:
        ``(I, 3)`` centres (same dtype as ``points``).

    Raises:
        DataError: Fewer pooled points than centres.
    """
    if points.shape[0] < num_points:
        raise DataError(
            f"k-means++ prototype initialisation needs at least {num_points} pooled training "
            f"points, got {points.shape[0]}; use more training instances or points per cloud, "
            "or set prototype_init to 'random' or 'medoid'."
        )
    data = _lexicographic(points.detach().to(torch.float64))
    generator = torch.Generator().manual_seed(seed)
    chosen = torch.empty(num_points, dtype=torch.int64)
    chosen[0] = torch.randint(data.shape[0], (1,), generator=generator)
    nearest = ((data - data[chosen[0]]) ** 2).sum(-1)
    for i in range(1, num_points):
        total = nearest.sum()
        if total <= 0:  # every point coincides with a centre: draw uniformly
            chosen[i] = torch.randint(data.shape[0], (1,), generator=generator)
        else:
            chosen[i] = torch.multinomial(nearest / total, 1, generator=generator)
        nearest = torch.minimum(nearest, ((data - data[chosen[i]]) ** 2).sum(-1))
    centres = data[chosen]
    for _ in range(iterations):
        _, assignment = nearest_neighbor(data, centres)
        sums = torch.zeros_like(centres).index_add_(0, assignment, data)
        counts = torch.bincount(assignment, minlength=num_points).to(data.dtype)
        filled = counts > 0
        centres = torch.where(filled[:, None], sums / counts.clamp_min(1)[:, None], centres)
    return centres.to(points.dtype)


def _resample(cloud: Tensor, num_points: int, generator: torch.Generator) -> Tensor:
    if cloud.shape[0] == num_points:
        return cloud.clone()
    if cloud.shape[0] > num_points:
        return cloud[torch.randperm(cloud.shape[0], generator=generator)[:num_points]].clone()
    return cloud[torch.randint(cloud.shape[0], (num_points,), generator=generator)].clone()


def random_prototype(clouds: Sequence[Tensor], num_points: int, seed: int = 0) -> Tensor:
    """One seeded random training shape, resampled to ``num_points`` points."""
    generator = torch.Generator().manual_seed(seed)
    pick = int(torch.randint(len(clouds), (1,), generator=generator))
    return _resample(clouds[pick].detach(), num_points, generator)


def medoid_prototype(clouds: Sequence[Tensor], num_points: int, seed: int = 0) -> Tensor:
    """The training shape with the least summed chamfer distance to all others, resampled."""
    generator = torch.Generator().manual_seed(seed)
    count = len(clouds)
    totals = torch.zeros(count, dtype=torch.float64)
    with torch.no_grad():
        for i in range(count):
            for j in range(i + 1, count):
                distance = float(chamfer_distance(clouds[i], clouds[j]))
                totals[i] += distance
                totals[j] += distance
    return _resample(clouds[int(totals.argmin())].detach(), num_points, generator)


def init_prototype(
    clouds: Sequence[Tensor],
    num_points: int,
    method: str = "kmeans++",
    seed: int = 0,
    kmeans_iterations: int = 5,
) -> Tensor:
    """Initial prototype ``(I, 3)`` of one category from its training clouds.

    Args:
        clouds: The category's complete training clouds, each ``(M_j, 3)``.
        num_points: I.
        method: ``kmeans++`` (default, the paper), ``medoid`` or ``random``.
        seed: Seed of the random draws.
        kmeans_iterations: Lloyd iterations of ``kmeans++``.

    Raises:
        DataError: No clouds, or too few points for ``kmeans++``.
        ValueError: Unknown method.
    """
    if len(clouds) == 0:
        raise DataError("prototype initialisation got no training clouds for a category")
    if method == "kmeans++":
        pooled = torch.cat([cloud.detach().reshape(-1, 3) for cloud in clouds])
        return kmeans_pp_prototype(pooled, num_points, seed, kmeans_iterations)
    if method == "medoid":
        return medoid_prototype(clouds, num_points, seed)
    if method == "random":
        return random_prototype(clouds, num_points, seed)
    raise ValueError(f"prototype init must be one of {PROTOTYPE_INITS}, got {method!r}")
