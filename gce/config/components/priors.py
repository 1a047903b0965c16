"""Torch-free config and specs of the built-in priors (``gce.priors``, paper §3.2-3.3, Table 2).

Each registered name is one row of Table 2, fixed by three switches: the points (instance
reconstruction, mean shape or none), the geometry branch and the semantics. The
implementations live in :mod:`gce.models.priors`.
"""

from __future__ import annotations

import dataclasses

from gce.config.schema import NON_NEGATIVE, bounded
from gce.registry import PLUGIN_API_VERSION, PluginSpec, Width

_API = f">={PLUGIN_API_VERSION.split('.')[0]}"


@dataclasses.dataclass
class PriorConfig:
    """Parameters of a built-in prior (its switches are fixed by the registered name).

    Attributes:
        semantic_dim: Cs of the semantic prototype the pipeline builds (DINOv2 ViT-S/14: 384);
            ignored by priors without semantics.
    """

    semantic_dim: int = bounded(384, NON_NEGATIVE)


def _prior(
    implementation: str, points: str | None, geometry: bool, semantic: bool, row: str
) -> PluginSpec:
    width = Width(("semantic_dim",)) if semantic else Width((), lambda _: 0)
    return PluginSpec(
        PriorConfig,
        f"gce.models.priors:{implementation}",
        "prior",
        plugin_api=_API,
        widths={"semantic_dim": width},
        traits={"points": points, "geometry": geometry, "semantic": semantic},
        description=row,
    )


NONE = _prior(
    "NoPrior", None, False, False, "No global context: the AG-Pose baseline (Table 2 row 0)."
)
INSTANCE_GEOMETRY = _prior(
    "InstanceGeometryPrior",
    "instance",
    True,
    False,
    "Instance reconstruction, geometry features only (Table 2 row 1).",
)
MEAN_SHAPE_SEMANTIC = _prior(
    "MeanShapeSemanticPrior",
    "mean_shape",
    False,
    True,
    "Category prototype points with semantic features, no geometry (Table 2 row 2).",
)
MEAN_SHAPE_GEO_SEMANTIC = _prior(
    "MeanShapeGeoSemanticPrior",
    "mean_shape",
    True,
    True,
    "Category prototype with geometry and semantic features (Table 2 row 3).",
)
INSTANCE_SEMANTIC = _prior(
    "InstanceSemanticPrior",
    "instance",
    True,
    True,
    "Instance reconstruction with geometry and semantic features: the full method (row 4).",
)
