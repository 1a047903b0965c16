"""Prediction heads after the keypoint features: NOCS, partial-cloud reconstruction, pose/size.

Paper §3.3 (NOCS after the self-attention module and MLP, reconstruction module) and §3.4
(pose and size regression), in AG-Pose's implementation (``model/Net_modules.py``):

- :class:`NOCSPredictor`: ``nocs_mlp`` (Conv1d+BN) -> 2 pre-LN self-attention blocks ->
  ``atten_mlp`` with one ``3 x 64``-bin head per category; softmax over the bins of each axis,
  then the expectation over the bin centres ``-0.5 + (i + 0.5) / 64`` (soft-argmax). Trained by
  regression only. The head is evaluated for the sample's category only (AG-Pose computes all
  C heads and ``index_select``s one; the selected rows are the same affine map, and the head
  costs 0.37 instead of 0.54 GFLOPs per object for 10 categories).
- :class:`Reconstructor`: decodes ``points_per_keypoint`` (10) offsets per keypoint from
  ``[mean_m(PE(kpt_m) + MLP(f_m)) ; MLP(f_m)]``; the reconstruction is offsets + keypoint, in
  the keypoints' frame. It reconstructs the observed partial cloud.
- :class:`PoseSizeEstimator`: per-keypoint ``[MLP(kpt) ; f ; MLP(nocs)]`` -> MLP -> concat its
  mean -> MLP -> average pool -> three heads: 6D rotation (y-first Gram-Schmidt, AG-Pose
  ``Ortho6d2Mat``), translation relative to the observed points' centroid, absolute metric
  size (no category prior). Two options that AG-Pose does not have, for short CPU schedules
  where the head otherwise collapses to one rotation per category
  (docs/ablation.md#why-the-yaw-comes-late): BatchNorm in the head (``norm="batch"``) and a
  rotation that corrects the closed-form NOCS-to-keypoint alignment
  (``rotation="procrustes_residual"``, Kabsch 1976) instead of regressing it from nothing.

Gradient stops (docs/reference-behaviour.md#gradient-stops): the pose head takes the keypoint NOCS
detached
(:attr:`PoseSizeEstimator.Config.detach_nocs`); the keypoint positions are *not* detached in
the reconstructor or the pose head. Parameter names follow AG-Pose (``nocs_mlp.0``,
``self_attn_layer.attn_blocks.{b}``, ``estimator.rotation_estimator.4``, ...), see
:mod:`gce.models.agpose_keys`.
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import Literal, cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gce.geometry.alignment import kabsch_rotation
from gce.models.attention import SelfAttnLayer

__all__ = [
    "NOCSPredictor",
    "PoseSizeEstimator",
    "Reconstructor",
    "bin_centres",
    "ortho6d_to_matrix",
]


def bin_centres(bins: int) -> Tensor:
    """Centres ``-0.5 + (i + 0.5) / bins`` of ``bins`` equal bins on ``[-0.5, 0.5]``: (bins,)."""
    return (torch.arange(bins, dtype=torch.float64) + 0.5).div(bins).sub(0.5).float()


def ortho6d_to_matrix(d6: Tensor, eps: float = 1e-8) -> Tensor:
    """AG-Pose's 6D -> rotation (``Ortho6d2Mat``): y-first Gram-Schmidt, columns ``[x|y|z]``.

    ``y = y_raw/|y_raw|``, ``z = (x_raw × y)/|x_raw × y|``, ``x = y × z``. Unlike Zhou et al.'s
    x-first order (:func:`gce.geometry.rotations.rotation_6d_to_matrix`) the predicted y axis —
    the symmetry axis of NOCS objects — is kept as is. Needed for AG-Pose checkpoints.

    Args:
        d6: ``(..., 6)`` = ``[x_raw (3), y_raw (3)]``.
        eps: Lower bound of the norms, as AG-Pose's ``normalize_vector``.

    Returns:
        ``(..., 3, 3)`` rotation matrices.
    """
    x_raw, y_raw = d6[..., :3], d6[..., 3:]
    y = y_raw / y_raw.norm(dim=-1, keepdim=True).clamp_min(eps)
    z = torch.cross(x_raw, y, dim=-1)
    z = z / z.norm(dim=-1, keepdim=True).clamp_min(eps)
    x = torch.cross(y, z, dim=-1)
    return torch.stack((x, y, z), dim=-1)


class NOCSPredictor(nn.Module):
    """Per-category soft-argmax NOCS coordinates of the keypoints (AG-Pose ``NOCS_Predictor``).

    Args:
        config: Widths, attention blocks, categories and bins.
    """

    @dataclasses.dataclass
    class Config:
        """NOCS predictor hyper-parameters (defaults: AG-Pose, HouseCat6D's 10 categories).

        Attributes:
            dim: Input keypoint-feature width (256).
            hidden: Hidden width of ``nocs_mlp`` and ``atten_mlp`` (512).
            num_blocks: Self-attention blocks (2).
            num_heads: Attention heads (4).
            dim_ffn: FFN hidden width (256).
            num_categories: C, one bin head per category (10 HouseCat6D, 6 NOCS).
            bins: Bins per axis (64).
        """

        dim: int = 256
        hidden: int = 512
        num_blocks: int = 2
        num_heads: int = 4
        dim_ffn: int = 256
        num_categories: int = 10
        bins: int = 64

    def __init__(self, config: Config | None = None) -> None:
        super().__init__()
        self.config = c = config or self.Config()
        self.nocs_mlp = nn.Sequential(
            nn.Conv1d(c.dim, c.hidden, 1),
            nn.BatchNorm1d(c.hidden),
            nn.ReLU(),
            nn.Conv1d(c.hidden, c.hidden, 1),
            nn.BatchNorm1d(c.hidden),
            nn.ReLU(),
            nn.Conv1d(c.hidden, c.dim, 1),
            nn.BatchNorm1d(c.dim),
        )
        self.self_attn_layer = SelfAttnLayer(c.num_blocks, c.dim, c.num_heads, c.dim_ffn)
        self.atten_mlp = nn.Sequential(
            nn.Conv1d(c.dim, c.hidden, 1),
            nn.ReLU(),
            nn.Conv1d(c.hidden, c.hidden, 1),
            nn.ReLU(),
            nn.Conv1d(c.hidden, c.num_categories * 3 * c.bins, 1),
        )
        self.bins_center: Tensor
        self.register_buffer("bins_center", bin_centres(c.bins), persistent=False)

    def bin_logits(self, kpt_features: Tensor, category: Tensor) -> Tensor:
        """Logits of the sample's category head: ``(B, M, 3, bins)``.

        Args:
            kpt_features: ``(B, M, dim)``.
            category: ``(B,)`` int64 0-based category ids.
        """
        c = self.config
        category = category.reshape(-1)
        if category.shape[0] != kpt_features.shape[0]:
            raise ValueError(
                f"category has {category.shape[0]} entries for a batch of {kpt_features.shape[0]}"
            )
        if category.numel() and (
            int(category.min()) < 0 or int(category.max()) >= c.num_categories
        ):
            raise ValueError(
                f"category ids must lie in [0, {c.num_categories - 1}] (num_categories="
                f"{c.num_categories}), got {category.tolist()}"
            )
        x = self.nocs_mlp(kpt_features.transpose(1, 2)).transpose(1, 2)
        x = self.self_attn_layer(x)
        x = self.atten_mlp[:4](x.transpose(1, 2))  # (B, hidden, M)
        last = cast(nn.Conv1d, self.atten_mlp[4])
        rows = 3 * c.bins
        # index_select, not ``[category]``: its CPU backward accumulates repeated categories
        # in a fixed order, advanced indexing's in a thread-dependent one
        weight = last.weight.view(c.num_categories, rows, -1).index_select(0, category)
        bias = cast(Tensor, last.bias).view(c.num_categories, rows).index_select(0, category)
        logits = torch.baddbmm(bias.unsqueeze(2), weight, x)  # (B, 3*bins, M)
        return logits.view(x.shape[0], 3, c.bins, -1).permute(0, 3, 1, 2)

    def forward(self, kpt_features: Tensor, category: Tensor) -> Tensor:
        """Predict keypoint NOCS coordinates.

        Args:
            kpt_features: ``(B, M, dim)`` keypoint features (GAFA or GCE-enhanced).
            category: ``(B,)`` int64 0-based category ids.

        Returns:
            ``(B, M, 3)`` coordinates in ``[-0.5, 0.5]`` (bin-centre expectations).
        """
        probs = F.softmax(self.bin_logits(kpt_features, category), dim=-1)
        return probs @ self.bins_center


class Reconstructor(nn.Module):
    """Keypoint-based reconstruction of the observed cloud (AG-Pose ``Reconstructor``).

    Args:
        config: Widths and offsets per keypoint.
    """

    @dataclasses.dataclass
    class Config:
        """Reconstructor hyper-parameters (defaults: AG-Pose).

        Attributes:
            dim: Keypoint-feature width (256).
            hidden: Decoder hidden width (512).
            points_per_keypoint: Offsets decoded per keypoint (10).
        """

        dim: int = 256
        hidden: int = 512
        points_per_keypoint: int = 10

    def __init__(self, config: Config | None = None) -> None:
        super().__init__()
        self.config = c = config or self.Config()
        self.pos_enc = nn.Sequential(
            nn.Conv1d(3, 64, 1),
            nn.ReLU(),
            nn.Conv1d(64, 128, 1),
            nn.ReLU(),
            nn.Conv1d(128, c.dim, 1),
        )
        self.mlp = nn.Sequential(nn.Conv1d(c.dim, c.dim, 1), nn.ReLU(), nn.Conv1d(c.dim, c.dim, 1))
        self.shape_decoder = nn.Sequential(
            nn.Conv1d(2 * c.dim, c.hidden, 1),
            nn.ReLU(),
            nn.Conv1d(c.hidden, c.hidden, 1),
            nn.ReLU(),
            nn.Conv1d(c.hidden, 3 * c.points_per_keypoint, 1),
        )

    def forward(self, kpt_xyz: Tensor, kpt_features: Tensor) -> tuple[Tensor, Tensor]:
        """Reconstruct ``M · points_per_keypoint`` points.

        Args:
            kpt_xyz: ``(B, M, 3)`` keypoints (not detached).
            kpt_features: ``(B, M, dim)`` keypoint features (AG-Pose: GAFA output).

        Returns:
            ``(reconstruction, delta)``, both ``(B, M · P, 3)``: point ``m · P + p`` is offset
            ``p`` of keypoint ``m``; ``reconstruction = delta + kpt`` in the keypoints' frame.
        """
        batch, num_kpt, _ = kpt_xyz.shape
        pe = self.pos_enc(kpt_xyz.transpose(1, 2))
        feat = self.mlp(kpt_features.transpose(1, 2))  # (B, dim, M)
        glob = (pe + feat).mean(dim=2, keepdim=True).expand_as(feat)
        delta = self.shape_decoder(torch.cat((glob, feat), dim=1))  # (B, 3P, M)
        ppk = self.config.points_per_keypoint
        delta = delta.transpose(1, 2).reshape(batch, num_kpt * ppk, 3)
        return delta + kpt_xyz.repeat_interleave(ppk, dim=1), delta


_IDENTITY_6D = torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])
"""The 6D ``[x_raw ; y_raw]`` of the identity under :func:`ortho6d_to_matrix`."""


def _mlp1d(widths: tuple[int, ...], batch_norm: bool = False) -> nn.Sequential:
    """Conv1d 1x1 layers with a ReLU after each (the estimator's point MLPs).

    With ``batch_norm`` a BatchNorm1d sits between each convolution and its ReLU.
    """
    layers: list[nn.Module] = []
    for w_in, w_out in itertools.pairwise(widths):
        layers.append(nn.Conv1d(w_in, w_out, 1))
        if batch_norm:
            layers.append(nn.BatchNorm1d(w_out))
        layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def _head(hidden: int, bottleneck: int, out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(hidden, hidden),
        nn.ReLU(),
        nn.Linear(hidden, bottleneck),
        nn.ReLU(),
        nn.Linear(bottleneck, out),
    )


class PoseSizeEstimator(nn.Module):
    """Direct regression of rotation, translation and size from keypoint correspondences.

    Args:
        config: Feature width and the NOCS gradient stop.
    """

    @dataclasses.dataclass
    class Config:
        """Pose/size head hyper-parameters (defaults: AG-Pose ``PoseSizeEstimator``).

        Attributes:
            dim: Keypoint-feature width (256).
            hidden: Width of ``pose_mlp1``'s first layer, ``pose_mlp2`` and the heads' input
                (512).
            bottleneck: Output width of ``pose_mlp1`` (concatenated with its mean, so
                ``pose_mlp2`` takes twice this) and the heads' second layer (256).
            detach_nocs: Stop the gradient from the pose head into the NOCS prediction
                (AG-Pose: yes).
            norm: ``"none"`` (AG-Pose: no normalisation in this head) or ``"batch"``:
                BatchNorm1d before every ReLU of the point MLPs and on the pooled features,
                so that what varies between samples reaches the three heads at unit scale
                (docs/ablation.md#why-the-yaw-comes-late). Not loadable from AG-Pose
                checkpoints.
            rotation: ``"regress"`` (AG-Pose: the 6D head's output is the rotation) or
                ``"procrustes_residual"``: the 6D head corrects the closed-form rotation
                that maps the keypoint NOCS onto the keypoints
                (:func:`gce.geometry.alignment.kabsch_rotation`, no gradient through it);
                a zero output keeps that rotation. Same parameters as ``"regress"``.
        """

        dim: int = 256
        hidden: int = 512
        bottleneck: int = 256
        detach_nocs: bool = True
        norm: Literal["none", "batch"] = "none"
        rotation: Literal["regress", "procrustes_residual"] = "regress"

    def __init__(self, config: Config | None = None) -> None:
        super().__init__()
        self.config = c = config or self.Config()
        if c.norm not in ("none", "batch"):
            raise ValueError(f"norm must be 'none' or 'batch', got {c.norm!r}")
        if c.rotation not in ("regress", "procrustes_residual"):
            raise ValueError(
                f"rotation must be 'regress' or 'procrustes_residual', got {c.rotation!r}"
            )
        bn = c.norm == "batch"
        self.pts_mlp1 = _mlp1d((3, 32, 64), bn)
        self.pts_mlp2 = _mlp1d((3, 32, 64), bn)
        self.pose_mlp1 = _mlp1d((64 + c.dim + 64, c.hidden, c.bottleneck), bn)
        self.pose_mlp2 = nn.Sequential(
            *_mlp1d((2 * c.bottleneck, c.hidden, c.hidden), bn), nn.AdaptiveAvgPool1d(1)
        )
        self.pooled_norm: nn.Module = nn.BatchNorm1d(c.hidden) if bn else nn.Identity()
        self.rotation_estimator = _head(c.hidden, c.bottleneck, 6)
        self.translation_estimator = _head(c.hidden, c.bottleneck, 3)
        self.size_estimator = _head(c.hidden, c.bottleneck, 3)

    def forward(
        self, kpt_xyz: Tensor, kpt_nocs: Tensor, kpt_features: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Regress the pose in the keypoints' frame.

        Args:
            kpt_xyz: ``(B, M, 3)`` keypoints, centred on the observed points' centroid.
            kpt_nocs: ``(B, M, 3)`` predicted keypoint NOCS (detached here when
                ``detach_nocs``).
            kpt_features: ``(B, M, dim)`` keypoint features.

        Returns:
            ``(rotation (B, 3, 3), translation (B, 3), size (B, 3))``; the translation is
            relative to the centroid the keypoints are centred on, the size is metric.
        """
        if self.config.detach_nocs:
            kpt_nocs = kpt_nocs.detach()
        feat = torch.cat(
            (
                self.pts_mlp1(kpt_xyz.transpose(1, 2)),
                kpt_features.transpose(1, 2),
                self.pts_mlp2(kpt_nocs.transpose(1, 2)),
            ),
            dim=1,
        )
        feat = self.pose_mlp1(feat)
        feat = torch.cat((feat, feat.mean(dim=2, keepdim=True).expand_as(feat)), dim=1)
        pooled = self.pooled_norm(self.pose_mlp2(feat).squeeze(2))
        d6 = self.rotation_estimator(pooled)
        if self.config.rotation == "regress":
            rotation = ortho6d_to_matrix(d6)
        else:
            with torch.no_grad():
                start = kabsch_rotation(kpt_nocs.detach(), kpt_xyz.detach())
            rotation = start @ ortho6d_to_matrix(d6 + _IDENTITY_6D.to(d6))
        return rotation, self.translation_estimator(pooled), self.size_estimator(pooled)
