"""Global-context priors (paper §3.2-3.3, Table 2): the canonical points and features fused.

A prior is three switches:

- ``points``: ``"instance"`` (the stage-2 semantic shape reconstruction of this object from its
  centred partial cloud) or ``"mean_shape"`` (the category prototype c^k), or none;
- ``geometry``: the fusion encodes the prior points with PointNet++;
- ``semantic``: the prior carries the category's semantic prototype c_sem^k (I x Cs), which the
  reconstruction inherits point by point (eq. 4).

The paper's Table 2 rows are the built-ins: ``none`` (row 0, the AG-Pose baseline),
``instance_geometry`` (1), ``mean_shape_semantic`` (2), ``mean_shape_geo_semantic`` (3) and
``instance_semantic`` (4, the full method).

A prior reads the trained shape stages through a :class:`ShapeBank` bound with
:meth:`ShapePrior.bind` by the pose task. Until bound (e.g. in the plugin contract checks) it
uses a seeded :class:`SyntheticShapeBank`.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol

import torch
from torch import Tensor, nn

from gce.config.schema import NON_NEGATIVE, bounded
from gce.models.interfaces import Prior, PriorOutput


class ShapeBank(Protocol):
    """What a prior needs from the trained shape stages (all tensors on the caller's device).

    Attributes:
        num_points: I, points per reconstruction.
        semantic_dim: Cs, width of the semantic prototypes (0: none built).
    """

    num_points: int
    semantic_dim: int

    def mean_shape(self, category: Tensor) -> Tensor:
        """Return the prototypes c^k of classes ``category (B,)`` as (B, I, 3), canonical."""
        ...

    def reconstruct(self, observed_xyz: Tensor, category: Tensor) -> Tensor:
        """Return stage-2 reconstructions (B, I, 3), canonical, from centred partial clouds."""
        ...

    def semantic(self, category: Tensor) -> Tensor:
        """Return the semantic prototypes c_sem^k of ``category (B,)`` as (B, I, Cs)."""
        ...


class SyntheticShapeBank(nn.Module):
    """A seeded stand-in bank of ellipsoid prototypes (contract checks and unit tests).

    The "reconstruction" scales each prototype by the extent of the observed cloud, so it
    depends on the input as a real regressor does.

    Args:
        num_categories: Number of classes.
        num_points: I.
        semantic_dim: Cs.
        seed: Seed of the prototypes and features.
    """

    def __init__(
        self, num_categories: int = 10, num_points: int = 64, semantic_dim: int = 16, seed: int = 0
    ) -> None:
        super().__init__()
        generator = torch.Generator().manual_seed(seed)
        directions = torch.randn(num_categories, num_points, 3, generator=generator)
        directions = directions / directions.norm(dim=-1, keepdim=True)
        radii = 0.05 + 0.1 * torch.rand(num_categories, 1, 3, generator=generator)
        self.prototypes: Tensor
        self.register_buffer("prototypes", directions * radii)
        self.semantics: Tensor
        self.register_buffer(
            "semantics", torch.randn(num_categories, num_points, semantic_dim, generator=generator)
        )
        self.num_points = num_points
        self.semantic_dim = semantic_dim

    def mean_shape(self, category: Tensor) -> Tensor:
        """Return the ellipsoid prototypes of ``category``."""
        return self.prototypes[category]

    def reconstruct(self, observed_xyz: Tensor, category: Tensor) -> Tensor:
        """Scale the prototype by the observed cloud's extent."""
        extent = observed_xyz.abs().amax(dim=1, keepdim=True).clamp_min(1e-3)
        prototype = self.prototypes[category]
        return prototype / prototype.abs().amax(dim=1, keepdim=True) * extent

    def semantic(self, category: Tensor) -> Tensor:
        """Return the random semantic features of ``category``."""
        return self.semantics[category]


@dataclasses.dataclass
class PriorConfig:
    """Parameters of a built-in prior (its switches are fixed by the registered name).

    Attributes:
        semantic_dim: Cs of the semantic prototype the pipeline builds (DINOv2 ViT-S/14: 384);
            ignored by priors without semantics.
    """

    semantic_dim: int = bounded(384, NON_NEGATIVE)


class ShapePrior(Prior):
    """Base of the built-in priors: reads points and semantics from a bound shape bank."""

    Config = PriorConfig
    _bank: ShapeBank | None

    def __init__(self, config: PriorConfig) -> None:
        super().__init__(config)
        self.semantic_dim = config.semantic_dim if self.semantic else 0
        object.__setattr__(self, "_bank", None)

    def bind(self, bank: ShapeBank) -> None:
        """Read the prior from ``bank`` (the trained shape stages).

        Raises:
            ValueError: The bank's semantic width differs from the configured one.
        """
        if self.semantic and bank.semantic_dim != self.semantic_dim:
            raise ValueError(
                f"prior expects {self.semantic_dim}-d semantic prototypes, the shape bank holds "
                f"{bank.semantic_dim}-d ones; set the prior's semantic_dim to {bank.semantic_dim}"
            )
        object.__setattr__(self, "_bank", bank)  # not a submodule: the bank is its own artifact

    @property
    def bank(self) -> ShapeBank:
        """The bound bank (a seeded synthetic one until :meth:`bind` is called)."""
        if self._bank is None:
            self.bind(SyntheticShapeBank(semantic_dim=self.semantic_dim))
        assert self._bank is not None
        return self._bank

    def forward(self, observed_xyz: Tensor, category: Tensor) -> PriorOutput:
        """Return the prior points (B, I, 3) and semantic features (B, I, Cs) or None."""
        if self.points is None:
            return PriorOutput(None, None)
        bank = self.bank
        with torch.no_grad():  # the shape stages are frozen during pose training
            if self.points == "instance":
                xyz = bank.reconstruct(observed_xyz, category)
            else:
                xyz = bank.mean_shape(category)
            semantic = bank.semantic(category) if self.semantic else None
        return PriorOutput(xyz.to(observed_xyz.dtype), semantic)


class NoPrior(ShapePrior):
    """No global context: the AG-Pose baseline (Table 2 row 0)."""

    points = None
    geometry = False
    semantic = False


class InstanceGeometryPrior(ShapePrior):
    """Instance reconstruction, geometry features only (Table 2 row 1)."""

    points = "instance"
    geometry = True
    semantic = False


class MeanShapeSemanticPrior(ShapePrior):
    """Category prototype points with semantic features, no geometry (Table 2 row 2)."""

    points = "mean_shape"
    geometry = False
    semantic = True


class MeanShapeGeoSemanticPrior(ShapePrior):
    """Category prototype with geometry and semantic features (Table 2 row 3)."""

    points = "mean_shape"
    geometry = True
    semantic = True


class InstanceSemanticPrior(ShapePrior):
    """Instance reconstruction with geometry and semantic features: the full method (row 4)."""

    points = "instance"
    geometry = True
    semantic = True
