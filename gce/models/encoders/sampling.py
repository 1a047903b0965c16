"""Point sampling made once per cloud and shared by the encoders that sample it alike.

The GCE-Pose network runs up to three PointNet++ encoders (paper §3.1-3.3): the pose network's
encoder on the observed cloud, the stage-2 shape-code regressor on the same cloud (one encoder
per category in the paper's appendix) and the fusion's geometry encoder on the reconstruction.
Their FPS chains (hundreds of sequential steps) and ball queries cost more time than their
FLOPs. A :class:`SamplingPlan` holds one cloud's sampling for every set-abstraction level; inside
:func:`shared_point_sampling` a plan is computed once per (sampling configuration, cloud) and
handed to every encoder that asks again, and a per-category encoder takes its rows of the
batch's plan (:meth:`SamplingPlan.rows`) instead of running its own chain. Outputs are the same
as without sharing: a plan is reused only for an equal cloud and an equal configuration.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
from collections.abc import Callable, Hashable, Iterator

import torch
from torch import Tensor

from gce.geometry.pointops import DistanceTable

__all__ = ["LevelSamples", "SamplingPlan", "shared_plan", "shared_point_sampling"]


@dataclasses.dataclass(frozen=True)
class LevelSamples:
    """One set-abstraction level's sampling.

    Attributes:
        new_xyz: ``(B, S, 3)`` FPS centres.
        sq_dist: ``(B, S, N)`` squared distances from the centres to the level's input points
            (columns in the FPS kernel's order, see :class:`gce.geometry.pointops.DistanceTable`).
        neighbours: Per ball-query scale, ``(B, S, k)`` int64 indices into the input points.
        interpolation: The feature-propagation step back to the level's input points: 3-NN
            weights ``(B, N, 3)`` and indices into the centres ``(B, N, 3)``
            (:func:`gce.geometry.pointops.three_nn_weights`).
    """

    new_xyz: Tensor
    sq_dist: DistanceTable
    neighbours: tuple[Tensor, ...]
    interpolation: tuple[Tensor, Tensor]

    def rows(self, index: Tensor) -> LevelSamples:
        """The samples of the clouds ``index`` (int64 ``(b,)``) of the batch."""
        table = DistanceTable(self.sq_dist.values[index], self.sq_dist.columns)
        weight, idx = self.interpolation
        return LevelSamples(
            self.new_xyz[index],
            table,
            tuple(n[index] for n in self.neighbours),
            (weight[index], idx[index]),
        )


@dataclasses.dataclass(frozen=True)
class SamplingPlan:
    """A batch of clouds' sampling for every level of one encoder configuration.

    Attributes:
        key: The encoder's ``sampling_key``: what the sampling depends on besides the cloud.
        levels: One :class:`LevelSamples` per level, finest first.
    """

    key: tuple[Hashable, ...]
    levels: tuple[LevelSamples, ...]

    def rows(self, index: Tensor) -> SamplingPlan:
        """The plan of the clouds ``index`` of the batch."""
        return SamplingPlan(self.key, tuple(level.rows(index) for level in self.levels))


_Entry = tuple[tuple[Hashable, ...], Tensor, SamplingPlan]
_SCOPE: contextvars.ContextVar[list[_Entry] | None] = contextvars.ContextVar(
    "gce_point_sampling_scope", default=None
)


@contextlib.contextmanager
def shared_point_sampling() -> Iterator[None]:
    """Within the block, :func:`shared_plan` computes each cloud's sampling once.

    Nested scopes share the outermost one's plans; leaving the outermost drops them.
    """
    if _SCOPE.get() is not None:
        yield
        return
    token = _SCOPE.set([])
    try:
        yield
    finally:
        _SCOPE.reset(token)


def _same_cloud(a: Tensor, b: Tensor) -> bool:
    if a is b:
        return True
    return a.shape == b.shape and a.dtype == b.dtype and a.device == b.device and torch.equal(a, b)


def shared_plan(
    key: tuple[Hashable, ...], xyz: Tensor, compute: Callable[[Tensor], SamplingPlan]
) -> SamplingPlan:
    """``compute(xyz)``, or the plan already made for an equal cloud and key in this scope.

    A cloud that requires grad is never shared: its centres carry the graph of its own input.
    """
    scope = _SCOPE.get()
    if scope is None or xyz.requires_grad:
        return compute(xyz)
    for entry_key, cloud, plan in scope:
        if entry_key == key and _same_cloud(cloud, xyz):
            return plan
    plan = compute(xyz)
    scope.append((key, xyz, plan))
    return plan
