"""Instance-Adaptive Keypoint Detector, IAKD (paper §3.1).

See docs/reference-behaviour.md#keypoint-detector.

Learnable queries ``Q0`` (M x C, xavier-normal, shared by all categories) pass through a stack
of pre-LN blocks (cross-attention over the N per-point features, self-attention among the
queries, FFN). Each updated query is compared with every point feature by cosine similarity;
divided by a temperature (0.1) and softmax-normalised over the points this is the heat map
``A`` (B, M, N), whose rows sum to one. Keypoints are ``A · P`` (convex combinations of the
observed points, in whatever frame the points are given) and keypoint features ``A · F``.

Module tree and parameter names follow AG-Pose's ``InstanceAdaptiveKeypointDetector``
(``kpt_query``, ``attn_layer.attn_blocks.{b}.*``), see :mod:`gce.models.agpose_keys`.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gce.models.attention import AttnLayer

__all__ = ["DetectedKeypoints", "KeypointDetector"]


class DetectedKeypoints(NamedTuple):
    """What the detector returns (B batch, M keypoints, N points, C channels).

    Attributes:
        xyz: ``(B, M, 3)`` keypoints, ``heatmap @ points`` (differentiable in both).
        features: ``(B, M, C)`` keypoint features, ``heatmap @ point_features``.
        heatmap: ``(B, M, N)`` softmax weights over the points; rows sum to one.
        queries: ``(B, M, C)`` the instance-adapted queries the heat map was computed from.
    """

    xyz: Tensor
    features: Tensor
    heatmap: Tensor
    queries: Tensor


class KeypointDetector(nn.Module):
    """Instance-adaptive keypoint detector: learnable queries, attention, cosine heat map.

    Args:
        config: Widths, counts and the heat-map temperature.
    """

    @dataclasses.dataclass
    class Config:
        """IAKD hyper-parameters (defaults: AG-Pose / the paper, §4 implementation details).

        Attributes:
            num_keypoints: M, learnable queries (96).
            dim: C, query and point-feature width (256 = 128 geometry + 128 image).
            num_blocks: Cross/self-attention blocks (4).
            num_heads: Attention heads (4).
            dim_ffn: FFN hidden width (256).
            dropout: Dropout inside the blocks (0).
            temperature: Divisor of the cosine similarity before the softmax (0.1).
            eps: Added to the norm product of the cosine similarity (1e-7, as AG-Pose).
        """

        num_keypoints: int = 96
        dim: int = 256
        num_blocks: int = 4
        num_heads: int = 4
        dim_ffn: int = 256
        dropout: float = 0.0
        temperature: float = 0.1
        eps: float = 1e-7

    def __init__(self, config: Config | None = None) -> None:
        super().__init__()
        self.config = config = config or self.Config()
        self.kpt_query = nn.Parameter(torch.empty(config.num_keypoints, config.dim))
        nn.init.xavier_normal_(self.kpt_query)
        self.attn_layer = AttnLayer(
            config.num_blocks, config.dim, config.num_heads, config.dim_ffn, config.dropout
        )

    def forward(self, points: Tensor, point_features: Tensor) -> DetectedKeypoints:
        """Detect keypoints on one batch of observed clouds.

        Args:
            points: ``(B, N, 3)`` observed points (AG-Pose: centred, augmented, metres).
            point_features: ``(B, N, C)`` per-point features (AG-Pose: ``[geometry 128 ;
                image 128]``, geometry channels first).

        Returns:
            :class:`DetectedKeypoints`.
        """
        if point_features.shape[:2] != points.shape[:2] or point_features.shape[-1] != (
            self.config.dim
        ):
            raise ValueError(
                f"expected point_features (B, N, {self.config.dim}) for points "
                f"{tuple(points.shape)}, got {tuple(point_features.shape)}"
            )
        batch = points.shape[0]
        queries = self.attn_layer(self.kpt_query.expand(batch, -1, -1), point_features)
        similarity = torch.bmm(queries, point_features.transpose(1, 2))
        norms = queries.norm(dim=2, keepdim=True) * point_features.norm(dim=2).unsqueeze(1)
        heatmap = F.softmax(similarity / (norms + self.config.eps) / self.config.temperature, 2)
        return DetectedKeypoints(
            xyz=torch.bmm(heatmap, points),
            features=torch.bmm(heatmap, point_features),
            heatmap=heatmap,
            queries=queries,
        )
