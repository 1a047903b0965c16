"""Global Context Enhanced (GCE) feature fusion (paper §3.3, eqs. 10-14) and the no-op fusion.

GCE fusion enriches the keypoint features F_kpt (B, M, C) with the global context of the
semantic shape reconstruction P_global (B, I, 3) and its semantic features c_sem (B, I, Cs):

- F_global = [PointNet++(P_global) | W_sem c_sem]  (B, I, C): ``geometry_dim`` channels of
  geometry features of the reconstruction and ``C - geometry_dim`` channels of semantics
  projected by a per-point linear map (as AG-Pose projects DINOv2 tokens 384 -> 128; the paper
  concatenates both, and the shared projection below needs both streams equally wide,
  docs/reference-behaviour.md#gce-fusion-slot). With geometry off, the semantics fill all C
  channels; with semantics off,
  the geometry does.
- F_kpt' = [F_kpt | PE_kpt(P_kpt)],  F_global' = [F_global | PE_global(P_global)]  (eq. 10):
  two separate learnable positional encodings, since keypoints live in the (augmented) camera
  frame and the reconstruction in the canonical object frame.
- F'' = LayerNorm(MLP_proj(F'))  for both streams with one shared MLP (eqs. 11-12).
- F_context = CrossAttn(F_kpt'', F_global'')  (eq. 13), keypoints as queries.
- F_gce = F_kpt + F_context  (eq. 14).

``gce_key`` and ``gce_value`` are this fusion consuming a semantic prototype built from DINOv2
key / value tokens: the fusion declares the token type, the pipeline builds that prototype.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
from torch import Tensor, nn

from gce.config.schema import AT_LEAST_ONE, DROPOUT, NON_NEGATIVE, bounded
from gce.models.interfaces import Fusion


def _as_yaml_data(value: Any) -> Any:
    """Tuples -> lists, so a nested node equals itself after a YAML round trip."""
    if isinstance(value, dict):
        return {key: _as_yaml_data(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_as_yaml_data(item) for item in value]
    return value


def _positional_encoding(width: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(3, width), nn.ReLU(), nn.Linear(width, width))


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


class GCEFusion(Fusion):
    """Cross-attention from keypoints to the semantic shape reconstruction (paper eqs. 10-14)."""

    Config = GCEFusionConfig
    prototype_tokens: str | None = "key"

    def __init__(self, config: GCEFusionConfig) -> None:
        super().__init__(config)
        width = config.feature_dim
        self.feature_dim = width
        self.global_feature_dim = config.semantics
        self.geometry: nn.Module | None = None
        self.geometry_adapter: nn.Module | None = None
        self.semantic_adapter: nn.Module | None = None
        geometry_width = 0
        if config.geometry_on:
            from gce.registry import get_registry

            geometry = self.geometry = get_registry().build(
                "gce.encoders", config.geometry_encoder, path="fusion.geometry_encoder"
            )
            geometry_width = config.geometry_dim if config.semantics else width
            encoder_width = int(geometry.out_dim)
            if encoder_width != geometry_width:
                self.geometry_adapter = nn.Linear(encoder_width, geometry_width)
        if config.semantics:
            self.semantic_adapter = nn.Linear(config.semantics, width - geometry_width)
        self.keypoint_position = _positional_encoding(config.positional_dim)
        self.global_position = _positional_encoding(config.positional_dim)
        self.projection = nn.Sequential(
            nn.Linear(width + config.positional_dim, width),
            nn.ReLU(),
            nn.Linear(width, width),
            nn.LayerNorm(width),
        )
        self.cross_attention = nn.MultiheadAttention(
            width, config.num_heads, dropout=config.dropout, batch_first=True
        )

    def global_features(self, global_xyz: Tensor, semantic: Tensor | None) -> Tensor:
        """Return F_global (B, I, C): geometry of the prior points and projected semantics."""
        parts = []
        if self.geometry is not None:
            geometry = self.geometry(global_xyz, None)
            if self.geometry_adapter is not None:
                geometry = self.geometry_adapter(geometry)
            parts.append(geometry)
        if self.semantic_adapter is not None:
            if semantic is None:
                raise ValueError(
                    "this GCE fusion was configured with semantic_dim > 0 but the prior "
                    "returned no semantic features"
                )
            parts.append(self.semantic_adapter(semantic))
        return parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1)

    def forward(
        self,
        keypoint_xyz: Tensor,
        keypoint_features: Tensor,
        global_xyz: Tensor | None,
        global_features: Tensor | None,
    ) -> Tensor:
        """Return F_gce = F_kpt + CrossAttn(F_kpt'', F_global'') (B, M, C)."""
        if global_xyz is None:
            raise ValueError("GCE fusion needs the prior's global points; use fusion 'none'")
        context = self.global_features(global_xyz, global_features)
        queries = self.projection(
            torch.cat([keypoint_features, self.keypoint_position(keypoint_xyz)], dim=-1)
        )
        keys = self.projection(torch.cat([context, self.global_position(global_xyz)], dim=-1))
        enhanced, _ = self.cross_attention(queries, keys, keys, need_weights=False)
        return keypoint_features + enhanced


class GCEKeyFusion(GCEFusion):
    """GCE fusion over a semantic prototype built from DINOv2 key tokens (the paper's choice)."""

    prototype_tokens = "key"


class GCEValueFusion(GCEFusion):
    """GCE fusion over a semantic prototype built from DINOv2 value tokens."""

    prototype_tokens = "value"


@dataclasses.dataclass
class NoFusionConfig:
    """Parameters of the no-op fusion.

    Attributes:
        feature_dim: Keypoint feature width C.
    """

    feature_dim: int = bounded(256, AT_LEAST_ONE)


class NoFusion(Fusion):
    """Passes the keypoint features through unchanged (AG-Pose baseline, Table 2 row 0)."""

    Config = NoFusionConfig
    prototype_tokens = None
    consumes_prior = False

    def __init__(self, config: NoFusionConfig) -> None:
        super().__init__(config)
        self.feature_dim = config.feature_dim

    def forward(
        self,
        keypoint_xyz: Tensor,
        keypoint_features: Tensor,
        global_xyz: Tensor | None,
        global_features: Tensor | None,
    ) -> Tensor:
        """Return ``keypoint_features``."""
        return keypoint_features
