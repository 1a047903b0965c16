"""Torch-free configs of the pose network and its loss (paper §3.3-3.5, eq. 18).

They live here, not beside the modules they configure, so that parsing and validating a recipe
imports neither torch nor Lightning (docs/architecture.md, "Component configs").
:class:`gce.models.gce_pose.GCEPoseNet` and :class:`gce.models.losses.PoseLoss` read them.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from gce.config.schema import (
    AT_LEAST_ONE,
    NON_NEGATIVE,
    POSITIVE,
    added_option,
    bounded,
    check_ranges,
)


@dataclasses.dataclass
class NetworkConfig:
    """Widths and counts of the keypoint core (defaults: the paper / AG-Pose).

    Attributes:
        feature_dim: C, keypoint feature width (256 = C1 geometry + C2 image).
        image_feature_dim: C2, image features per point after the projection (128).
        num_keypoints: M, learnable keypoint queries (96).
        attention_heads: Heads of every attention block (4).
        attention_ffn: FFN width of the attention blocks (256).
        detector_blocks: IAKD cross/self-attention blocks (4).
        detector_temperature: IAKD heat-map temperature (0.1).
        gafa_neighbours: k of each GAFA block ((16, 32)).
        gafa_tau: GAFA cosine divisor (5.0).
        nocs_hidden: NOCS predictor hidden width (512).
        nocs_blocks: NOCS predictor self-attention blocks (2).
        nocs_bins: Soft-argmax bins per axis (64).
        reconstructor_hidden: Keypoint reconstructor hidden width (512).
        points_per_keypoint: Points the reconstructor decodes per keypoint (10).
        pose_hidden: Pose/size head hidden width (512).
        pose_bottleneck: Pose/size head bottleneck width (256).
        pose_head_norm: ``none`` (AG-Pose) or ``batch``: BatchNorm1d in the pose/size head's
            MLPs and on its pooled features (a demo option against the head's collapse to one
            rotation per category, docs/ablation.md#why-the-yaw-comes-late).
        pose_rotation: ``regress`` (AG-Pose) or ``procrustes_residual``: the head corrects
            the closed-form rotation from the keypoint NOCS to the keypoints (a demo option,
            same page).
        image_projection_order: ``project_first`` (fewest FLOPs) or ``sample_first``
            (AG-Pose's order); equal outputs up to float rounding.
        activation_checkpointing: Recompute the PointNet++ levels and the GAFA blocks in
            backward instead of keeping their activations (less memory, more time; same
            gradients and BatchNorm statistics, sampling indices kept): see
            :mod:`gce.models.checkpointing`.
    """

    feature_dim: int = bounded(256, AT_LEAST_ONE)
    image_feature_dim: int = bounded(128, AT_LEAST_ONE)
    num_keypoints: int = bounded(96, AT_LEAST_ONE)
    attention_heads: int = bounded(4, AT_LEAST_ONE)
    attention_ffn: int = bounded(256, AT_LEAST_ONE)
    detector_blocks: int = bounded(4, AT_LEAST_ONE)
    detector_temperature: float = bounded(0.1, POSITIVE)
    gafa_neighbours: tuple[int, ...] = bounded((16, 32), AT_LEAST_ONE)
    gafa_tau: float = bounded(5.0, POSITIVE)
    nocs_hidden: int = bounded(512, AT_LEAST_ONE)
    nocs_blocks: int = bounded(2, AT_LEAST_ONE)
    nocs_bins: int = bounded(64, AT_LEAST_ONE)
    reconstructor_hidden: int = bounded(512, AT_LEAST_ONE)
    points_per_keypoint: int = bounded(10, AT_LEAST_ONE)
    pose_hidden: int = bounded(512, AT_LEAST_ONE)
    pose_bottleneck: int = bounded(256, AT_LEAST_ONE)
    pose_head_norm: Literal["none", "batch"] = added_option("none")
    pose_rotation: Literal["regress", "procrustes_residual"] = added_option("regress")
    image_projection_order: Literal["project_first", "sample_first"] = "project_first"
    activation_checkpointing: bool = False

    def __post_init__(self) -> None:
        check_ranges(self)
        if not 0 < self.image_feature_dim < self.feature_dim:
            raise ValueError(
                f"image_feature_dim must lie in (0, feature_dim={self.feature_dim}), got "
                f"{self.image_feature_dim}"
            )
        if self.feature_dim % self.attention_heads:
            raise ValueError("feature_dim must be divisible by attention_heads")

    @property
    def point_feature_dim(self) -> int:
        """C1, the width the point encoder must output."""
        return self.feature_dim - self.image_feature_dim


@dataclasses.dataclass
class PoseLossConfig:
    """Loss options.

    Attributes:
        variant: ``"paper"`` (GCE-Pose's equations) or ``"agpose"`` (AG-Pose's code).
        weights: Per-term weight overrides, keyed by the variant's term names (paper: ocd,
            div, rec, nocs, pose; agpose: pose, nocs, cd, diversity, recon, delta);
            unnamed terms keep :data:`gce.models.losses.DEFAULT_WEIGHTS`.
        tau1: Object-aware outlier threshold τ1 in NOCS units (eq. 1).
        tau2: Diversity threshold τ2 in NOCS units (eq. 3, paper variant).
        diversity_reduction: ``"sum"`` over ordered pairs (eq. 3) or ``"mean"``.
        agpose_diversity_threshold: AG-Pose's diversity threshold in metres (0.01).
        object_aware: Restrict to ``P*`` — paper: L_ocd and L_rec; agpose: the
            reconstruction chamfer only (AG-Pose: NOCS yes, HouseCat6D no). Needs
            ``target.mask`` or ``target.model``.
        nocs_beta: Smooth-L1 β of the NOCS term (AG-Pose 0.1).
        canonicalize_symmetric: Replace the GT rotation of ``target.symmetric`` samples by
            its max-trace member about y.
    """

    variant: Literal["paper", "agpose"] = "paper"
    weights: dict[str, float] | None = bounded(None, NON_NEGATIVE)
    tau1: float = bounded(0.1, POSITIVE)
    tau2: float = bounded(0.2, POSITIVE)
    diversity_reduction: Literal["sum", "mean"] = "sum"
    agpose_diversity_threshold: float = bounded(0.01, POSITIVE)
    object_aware: bool = True
    nocs_beta: float = bounded(0.1, NON_NEGATIVE)
    canonicalize_symmetric: bool = True
