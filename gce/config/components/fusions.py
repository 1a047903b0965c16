"""Torch-free configs and specs of the built-in fusions (``gce.fusions``, paper §3.4).

``gce_key`` / ``gce_value``: the GCE fusion (eqs. 10-14) over a semantic prototype built from
DINOv2 key / value tokens; ``none``: the AG-Pose baseline (Table 2 row 0). The implementations
live in :mod:`gce.models.fusion`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from gce.config.schema import AT_LEAST_ONE, DROPOUT, NON_NEGATIVE, bounded
from gce.registry import PLUGIN_API_VERSION, PluginSpec, Width

_API = f">={PLUGIN_API_VERSION.split('.')[0]}"


def _as_yaml_data(value: Any) -> Any:
    """Tuples -> lists, so a nested node equals itself after a YAML round trip."""
    if isinstance(value, dict):
        return {key: _as_yaml_data(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_as_yaml_data(item) for item in value]
    return value


@dataclasses.dataclass
class GCEFusionConfig:
    """Parameters of the GCE fusion.

    Attributes:
        feature_dim: Keypoint feature width C (paper: 256).
        semantic_dim: Width Cs of the prior's semantic features (DINOv2 ViT-S/14: 384; 0 when
            the prior carries none). None: follow the prior (the pose stage fills it in;
            384 when the fusion is built on its own).
        use_geometry: Encode the prior points with ``geometry_encoder`` (the prior's Table 2
            geometry switch). None: follow the prior (True when built on its own).
        geometry_dim: Channels of F_global taken by geometry when semantics are present too.
        geometry_encoder: Point-encoder node (``gce.encoders``) for P_global's geometry.
        positional_dim: Width of each positional encoding.
        num_heads: Cross-attention heads (AG-Pose's blocks: 4).
        dropout: Attention dropout.
    """

    feature_dim: int = bounded(256, AT_LEAST_ONE)
    semantic_dim: int | None = bounded(None, NON_NEGATIVE)
    use_geometry: bool | None = None
    geometry_dim: int = bounded(128, AT_LEAST_ONE)
    geometry_encoder: dict[str, Any] = dataclasses.field(
        default_factory=lambda: {"name": "pointnet2_msg"}
    )
    positional_dim: int = bounded(64, AT_LEAST_ONE)
    num_heads: int = bounded(4, AT_LEAST_ONE)
    dropout: float = bounded(0.0, DROPOUT)

    def __post_init__(self) -> None:
        self.geometry_encoder = _as_yaml_data(self.geometry_encoder)
        if self.use_geometry is False and self.semantic_dim == 0:
            raise ValueError("a GCE fusion needs geometry, semantics or both")
        if self.geometry_on and self.semantics and not 0 < self.geometry_dim < self.feature_dim:
            raise ValueError(
                f"geometry_dim must lie in (0, feature_dim={self.feature_dim}), got "
                f"{self.geometry_dim}"
            )
        if self.feature_dim % self.num_heads:
            raise ValueError(
                f"feature_dim {self.feature_dim} is not divisible by num_heads {self.num_heads}"
            )

    @property
    def geometry_on(self) -> bool:
        """Whether the geometry branch is built (None counts as on)."""
        return self.use_geometry is not False

    @property
    def semantics(self) -> int:
        """The semantic width in effect (None counts as 384, DINOv2 ViT-S/14)."""
        return 384 if self.semantic_dim is None else self.semantic_dim


@dataclasses.dataclass
class NoFusionConfig:
    """Parameters of the no-op fusion.

    Attributes:
        feature_dim: Keypoint feature width C.
    """

    feature_dim: int = bounded(256, AT_LEAST_ONE)


_FUSION = "gce.models.fusion"


def _gce(tokens: str, implementation: str, what: str) -> PluginSpec:
    return PluginSpec(
        GCEFusionConfig,
        f"{_FUSION}:{implementation}",
        "fusion",
        plugin_api=_API,
        widths={"global_feature_dim": Width(("semantic_dim",))},
        traits={"prototype_tokens": tokens, "consumes_prior": True},
        description=f"GCE fusion over a semantic prototype built from DINOv2 {tokens} tokens"
        f"{what}.",
    )


GCE_KEY = _gce("key", "GCEKeyFusion", " (the paper's choice)")
GCE_VALUE = _gce("value", "GCEValueFusion", "")
NONE = PluginSpec(
    NoFusionConfig,
    f"{_FUSION}:NoFusion",
    "fusion",
    plugin_api=_API,
    widths={"global_feature_dim": Width((), lambda _: 0)},
    traits={"prototype_tokens": None, "consumes_prior": False},
    description="Passes the keypoint features through unchanged (AG-Pose baseline, Table 2 row 0).",
)
