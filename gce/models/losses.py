"""Training losses of the pose network: the paper's reading (default) and AG-Pose's.

**Paper** (GCE-Pose §3.1, §3.3, §3.5, eqs. 1-3, 17-20; appendix: τ1 = 0.1, τ2 = 0.2,
λ = (2, 2, 15, 0.3, 0.3)):

``L_all = 2·L_ocd + 2·L_div + 15·L_rec + 0.3·L_nocs + 0.3·L_pose``

- object-aware points ``P*`` (eq. 1): observed points ``x`` whose GT-pose NOCS coordinates
  ``(x - t)/‖s‖ · R`` lie within **τ1 = 0.1 NOCS units** of the GT instance model (the model is
  given in NOCS units, canonical frame), or a precomputed mask (AG-Pose's ``pc_mask``);
- ``L_ocd`` (eq. 2): mean over keypoints of the distance (metres) to the nearest point of
  ``P*``;
- ``L_div`` (eq. 3): ``Σ_{i≠j} max(0, τ2 - ‖k_i - k_j‖)`` over *ordered* keypoint pairs, with
  distances in **NOCS units** (metric distance / ‖s_gt‖) and **τ2 = 0.2**, averaged over the
  batch. The paper gives τ1 and τ2 without units; NOCS units are the reading under which both
  are meaningful for objects of any size (a 0.2 m radius would cover a whole mug). Note the sum
  grows with M²; ``diversity_reduction="mean"`` divides by ``M(M-1)``;
- ``L_rec`` (eq. 17): one-directional, mean over reconstructed points of the distance (metres)
  to the nearest point of ``P*``;
- ``L_nocs``: Smooth-L1 (β = 0.1, summed over xyz, mean over keypoints) between the predicted
  keypoint NOCS and the GT-pose projection of the *non-detached* predicted keypoints
  (the loss moves its own target, docs/reference-behaviour.md#gradient-stops);
- ``L_pose = ‖R_gt - R‖_F + ‖t_gt - t‖₂ + ‖s_gt - s‖₂``, averaged over the batch.

**AG-Pose** (``variant="agpose"``, docs/reference-behaviour.md#ag-pose-loss-quirks):
``0.3·pose + 2·nocs + 2·cd + 10·diversity + 15·recon + 1·delta`` with the column-wise rotation
distance, the unmasked keypoint→points distance, ``mean_{i≠j} max(0, 1 - d_ij / 0.01 m)``, the
symmetric (½ + ½) reconstruction chamfer restricted to ``P*`` only when ``object_aware`` (NOCS:
yes, HouseCat6D: no) and the offset regulariser ``mean ‖recon_delta‖``.

In both, a sample whose ``P*`` is empty contributes zero to the masked terms, which are still
divided by the batch size (AG-Pose's ``ChamferDis_with_mask``). Symmetric classes: the GT
rotation is replaced by its max-trace member about y
(:func:`gce.geometry.rotations.canonicalize_symmetric_y`, idempotent, so labels canonicalised
by the data pipeline are unchanged) before every term.

Every loss returns a dict of **unweighted** named terms plus ``"total"`` (the weighted sum), so a
non-finite term can be named (:func:`check_finite`). Nearest-neighbour distances are computed
locally with ``torch.cdist`` in its exact (difference-based) mode, since ``gce.geometry.chamfer``
was not available when this was written.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Literal, NamedTuple, cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gce.config.network import PoseLossConfig
from gce.errors import RecipeError
from gce.geometry.rotations import canonicalize_symmetric_y

__all__ = [
    "DEFAULT_WEIGHTS",
    "PoseLoss",
    "PosePrediction",
    "PoseTarget",
    "chamfer_two_way",
    "check_finite",
    "diversity_hinge",
    "diversity_linear",
    "nearest_distance",
    "nonfinite_terms",
    "object_aware_mask",
    "pose_distance",
    "smooth_l1",
    "to_nocs",
]

DEFAULT_WEIGHTS: dict[str, dict[str, float]] = {
    "paper": {"ocd": 2.0, "div": 2.0, "rec": 15.0, "nocs": 0.3, "pose": 0.3},
    "agpose": {"pose": 0.3, "nocs": 2.0, "cd": 2.0, "diversity": 10.0, "recon": 15.0, "delta": 1.0},
}
"""Loss weights of each variant, keyed by term name (paper appendix; AG-Pose's configs)."""

_NOCS_EPS = 1e-8
"""Added to ‖s‖ when projecting to NOCS, as AG-Pose does."""


class PosePrediction(NamedTuple):
    """Network outputs the losses read, all in the original camera frame, metres.

    Attributes:
        keypoints: ``(B, M, 3)`` predicted keypoints (augmentation undone).
        keypoint_nocs: ``(B, M, 3)`` predicted keypoint NOCS coordinates.
        reconstruction: ``(B, R, 3)`` reconstructed observed cloud.
        rotation: ``(B, 3, 3)``.
        translation: ``(B, 3)``.
        size: ``(B, 3)`` metric box extents.
        reconstruction_delta: ``(B, R, 3)`` the reconstructor's offsets (needed by the AG-Pose
            ``delta`` term only; AG-Pose takes them in the augmented frame).
    """

    keypoints: Tensor
    keypoint_nocs: Tensor
    reconstruction: Tensor
    rotation: Tensor
    translation: Tensor
    size: Tensor
    reconstruction_delta: Tensor | None = None


class PoseTarget(NamedTuple):
    """Labels of one batch.

    Attributes:
        points: ``(B, N, 3)`` observed points, camera frame, metres.
        rotation: ``(B, 3, 3)`` GT rotation (object -> camera).
        translation: ``(B, 3)`` GT translation, metres.
        size: ``(B, 3)`` GT metric extents; ``‖size‖`` is the NOCS normaliser.
        symmetric: ``(B,)`` bool, y-symmetric classes (canonicalised rotation), or ``None``.
        mask: ``(B, N)`` bool object-aware mask (eq. 1, AG-Pose ``pc_mask``), or ``None``.
        model: ``(B, P, 3)`` GT instance model points in NOCS units (canonical frame), used to
            compute the mask when ``mask`` is ``None``.
    """

    points: Tensor
    rotation: Tensor
    translation: Tensor
    size: Tensor
    symmetric: Tensor | None = None
    mask: Tensor | None = None
    model: Tensor | None = None


def _dist(a: Tensor, b: Tensor) -> Tensor:
    """Exact Euclidean distances ``(B, S, T)`` (no ``|a|²+|b|²-2ab`` cancellation)."""
    return torch.cdist(a, b, compute_mode="donot_use_mm_for_euclid_dist")


def to_nocs(points: Tensor, rotation: Tensor, translation: Tensor, size: Tensor) -> Tensor:
    """Camera-frame points ``(B, N, 3)`` to NOCS under a pose: ``(x - t)/‖s‖ · R``."""
    scale = size.norm(dim=-1).view(-1, 1, 1) + _NOCS_EPS
    return (points - translation.unsqueeze(1)) / scale @ rotation


def nearest_distance(source: Tensor, target: Tensor, target_mask: Tensor | None = None) -> Tensor:
    """Distance from each source point to its nearest (valid) target point.

    Args:
        source: ``(B, S, 3)``.
        target: ``(B, T, 3)``.
        target_mask: ``(B, T)`` bool, the targets that count; ``None``: all.

    Returns:
        ``(B, S)``; ``inf`` where a sample has no valid target.
    """
    dist = _dist(source, target)
    if target_mask is not None:
        dist = dist.masked_fill(~target_mask.unsqueeze(1), float("inf"))
    return dist.min(dim=2).values


def object_aware_mask(
    points: Tensor,
    model: Tensor,
    rotation: Tensor,
    translation: Tensor,
    size: Tensor,
    tau: float = 0.1,
) -> Tensor:
    """Eq. 1: observed points within ``tau`` (NOCS units) of the GT-posed instance model.

    Args:
        points: ``(B, N, 3)`` observed points, camera frame.
        model: ``(B, P, 3)`` instance model points in NOCS units, canonical frame.
        rotation: ``(B, 3, 3)`` GT rotation.
        translation: ``(B, 3)`` GT translation.
        size: ``(B, 3)`` GT extents.
        tau: Outlier threshold τ1 in NOCS units.

    Returns:
        ``(B, N)`` bool.
    """
    with torch.no_grad():
        nocs = to_nocs(points, rotation, translation, size)
        return nearest_distance(nocs, model) < tau


def _effective_mask(
    mask: Tensor | None, batch: int, device: torch.device
) -> tuple[Tensor | None, Tensor]:
    """``(mask, valid)``: samples with an empty mask get an all-true one and ``valid = False``.

    The masked terms are then finite everywhere (no ``inf`` / ``nan`` enters the graph, so no
    ``nan`` gradient can leave it) and the invalid samples are zeroed afterwards.
    """
    if mask is None:
        return None, torch.ones(batch, dtype=torch.bool, device=device)
    valid = mask.any(dim=1)
    return mask | ~valid.unsqueeze(1), valid


def _masked_batch_mean(per_sample: Tensor, valid: Tensor) -> Tensor:
    """Sum of valid per-sample values divided by the batch size (empty samples count zero)."""
    return (per_sample * valid.to(per_sample.dtype)).sum() / per_sample.numel()


def diversity_hinge(keypoints: Tensor, tau: float, reduction: Literal["sum", "mean"]) -> Tensor:
    """Eq. 3 per sample: ``Σ_{i≠j} max(0, τ - ‖k_i - k_j‖)`` (ordered pairs): ``(B,)``.

    Args:
        keypoints: ``(B, M, 3)`` in the units of ``tau``.
        tau: Threshold τ2.
        reduction: ``"sum"`` (eq. 3) or ``"mean"`` (divided by ``M(M-1)``).
    """
    m = keypoints.shape[1]
    dist = (keypoints.unsqueeze(2) - keypoints.unsqueeze(1)).norm(dim=-1)
    off_diagonal = ~torch.eye(m, dtype=torch.bool, device=keypoints.device)
    hinge = F.relu(tau - dist) * off_diagonal
    total = hinge.sum(dim=(1, 2))
    return total / (m * (m - 1)) if reduction == "mean" else total


def diversity_linear(keypoints: Tensor, threshold: float = 0.01) -> Tensor:
    """AG-Pose's diversity: ``mean_{i≠j} max(0, 1 - d_ij / threshold)`` per sample: ``(B,)``."""
    m = keypoints.shape[1]
    dist = (keypoints.unsqueeze(2) - keypoints.unsqueeze(1)).norm(dim=-1)
    off_diagonal = ~torch.eye(m, dtype=torch.bool, device=keypoints.device)
    return (F.relu(1.0 - dist / threshold) * off_diagonal).sum(dim=(1, 2)) / (m * (m - 1))


def chamfer_two_way(points: Tensor, recon: Tensor, mask: Tensor | None = None) -> Tensor:
    """AG-Pose's chamfer ``½ mean_p min_q ‖p-q‖ + ½ mean_q min_p ‖q-p‖`` per sample: ``(B,)``.

    Args:
        points: ``(B, N, 3)`` observed points.
        recon: ``(B, R, 3)`` reconstruction.
        mask: ``(B, N)`` bool, the observed points that count; ``None``: all. A sample without
            any gives ``inf`` (callers skip it).
    """
    dist = _dist(points, recon)  # (B, N, R)
    if mask is None:
        return 0.5 * dist.min(dim=2).values.mean(1) + 0.5 * dist.min(dim=1).values.mean(1)
    valid = mask.to(dist.dtype)
    to_recon = (dist.min(dim=2).values * valid).sum(1) / valid.sum(1).clamp_min(1.0)
    to_points = dist.masked_fill(~mask.unsqueeze(2), float("inf")).min(dim=1).values.mean(1)
    return 0.5 * to_recon + 0.5 * to_points


def smooth_l1(pred: Tensor, target: Tensor, beta: float = 0.1) -> Tensor:
    """Smooth-L1 summed over the last axis and averaged over the rest (AG-Pose ``SmoothL1Dis``)."""
    return F.smooth_l1_loss(pred, target, reduction="none", beta=beta).sum(-1).mean()


def pose_distance(
    prediction: PosePrediction, target: PoseTarget, rotation: Tensor, column_wise: bool
) -> dict[str, Tensor]:
    """Rotation, translation and size distances, batch means.

    Args:
        prediction: Predicted pose.
        target: Labels (translation and size are read from it).
        rotation: The (canonicalised) GT rotation.
        column_wise: AG-Pose's mean over columns of ``‖R̂[:, j] - R[:, j]‖`` instead of the
            Frobenius norm.

    Returns:
        ``{"rotation", "translation", "size"}``.
    """
    diff = prediction.rotation - rotation
    rot = diff.norm(dim=1).mean() if column_wise else diff.flatten(1).norm(dim=1).mean()
    return {
        "rotation": rot,
        "translation": (prediction.translation - target.translation).norm(dim=-1).mean(),
        "size": (prediction.size - target.size).norm(dim=-1).mean(),
    }


def nonfinite_terms(terms: Mapping[str, Tensor]) -> list[str]:
    """The names of the loss terms holding a NaN or an infinity."""
    return [name for name, value in terms.items() if not bool(torch.isfinite(value).all())]


def check_finite(terms: dict[str, Tensor]) -> None:
    """Raise ``FloatingPointError`` naming every non-finite loss term."""
    bad = nonfinite_terms(terms)
    if bad:
        values = ", ".join(f"{name}={terms[name].detach().tolist()}" for name in bad)
        raise FloatingPointError(f"non-finite loss terms: {values}")


class PoseLoss(nn.Module):
    """The pose network's training loss (paper eq. 18, or AG-Pose's).

    Args:
        config: Variant, weights and thresholds.
    """

    Config = PoseLossConfig

    def __init__(self, config: PoseLossConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or PoseLossConfig()
        if config.variant not in DEFAULT_WEIGHTS:
            raise RecipeError(
                f"loss.variant must be one of {sorted(DEFAULT_WEIGHTS)}, got {config.variant!r}"
            )
        defaults = DEFAULT_WEIGHTS[config.variant]
        unknown = sorted(set(config.weights or {}) - set(defaults))
        if unknown:
            raise RecipeError(
                f"loss.weights has unknown terms {unknown} for variant {config.variant!r}; "
                f"its terms are {sorted(defaults)}"
            )
        self.weights: dict[str, float] = {**defaults, **(config.weights or {})}

    def _mask(self, target: PoseTarget, rotation: Tensor) -> Tensor | None:
        if not self.config.object_aware:
            return None
        if target.mask is not None:
            return target.mask.bool()
        if target.model is None:
            raise ValueError(
                "object_aware loss needs target.mask (B, N) or target.model (B, P, 3, NOCS "
                "units); provide one, or set loss object_aware: false"
            )
        return object_aware_mask(
            target.points, target.model, rotation, target.translation, target.size, self.config.tau1
        )

    def forward(self, prediction: PosePrediction, target: PoseTarget) -> dict[str, Tensor]:
        """Compute the named, unweighted terms and their weighted ``"total"``.

        Returns:
            Paper: ``ocd, div, rec, nocs, pose`` (+ ``pose_rotation``, ``pose_translation``,
            ``pose_size``); agpose: ``pose, nocs, cd, diversity, recon, delta`` (+ the pose
            parts); and ``total``.
        """
        rotation = target.rotation
        if self.config.canonicalize_symmetric and target.symmetric is not None:
            sym = target.symmetric.bool().view(-1, 1, 1)
            rotation = torch.where(sym, canonicalize_symmetric_y(rotation), rotation)
        mask = self._mask(target, rotation)
        nocs_target = to_nocs(prediction.keypoints, rotation, target.translation, target.size)
        nocs = smooth_l1(prediction.keypoint_nocs, nocs_target, self.config.nocs_beta)
        paper = self.config.variant == "paper"
        pose_parts = pose_distance(prediction, target, rotation, column_wise=not paper)
        terms = {"pose": cast(Tensor, sum(pose_parts.values())), "nocs": nocs}
        terms.update({f"pose_{name}": value for name, value in pose_parts.items()})
        variant_terms = self._paper_terms if paper else self._agpose_terms
        terms.update(variant_terms(prediction, target, mask))
        terms["total"] = cast(
            Tensor, sum(self.weights[name] * terms[name] for name in self.weights)
        )
        return terms

    def _paper_terms(
        self, prediction: PosePrediction, target: PoseTarget, mask: Tensor | None
    ) -> dict[str, Tensor]:
        mask, valid = _effective_mask(mask, target.points.shape[0], target.points.device)
        kpt_dist = nearest_distance(prediction.keypoints, target.points, mask)
        rec_dist = nearest_distance(prediction.reconstruction, target.points, mask)
        scale = target.size.norm(dim=-1).view(-1, 1, 1) + _NOCS_EPS
        div = diversity_hinge(
            prediction.keypoints / scale, self.config.tau2, self.config.diversity_reduction
        )
        return {
            "ocd": _masked_batch_mean(kpt_dist.mean(1), valid),
            "div": div.mean(),
            "rec": _masked_batch_mean(rec_dist.mean(1), valid),
        }

    def _agpose_terms(
        self, prediction: PosePrediction, target: PoseTarget, mask: Tensor | None
    ) -> dict[str, Tensor]:
        if prediction.reconstruction_delta is None:
            raise ValueError("the agpose loss needs prediction.reconstruction_delta")
        mask, valid = _effective_mask(mask, target.points.shape[0], target.points.device)
        recon = chamfer_two_way(target.points, prediction.reconstruction, mask)
        threshold = self.config.agpose_diversity_threshold
        return {
            "cd": nearest_distance(prediction.keypoints, target.points).mean(),
            "diversity": diversity_linear(prediction.keypoints, threshold).mean(),
            "recon": _masked_batch_mean(recon, valid),
            "delta": prediction.reconstruction_delta.norm(dim=-1).mean(),
        }
