"""Least-squares rotation between corresponding point sets (Kabsch 1976; Umeyama, PAMI 1991).

Used by the pose head's ``procrustes_residual`` rotation option
(:class:`gce.models.heads.PoseSizeEstimator`): the closed-form rotation that maps the predicted
keypoint NOCS onto the observed keypoints is the starting point the head corrects.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["kabsch_rotation"]


def kabsch_rotation(source: Tensor, target: Tensor, weights: Tensor | None = None) -> Tensor:
    """Rotation ``R`` minimising ``sum_m w_m |R (s_m - s̄) - (t_m - t̄)|²`` (proper, det +1).

    Computed in float64: the SVD of a 3 x 3 cross-covariance is cheap and float32 loses the
    smallest singular direction on flat point sets.

    Args:
        source: ``(B, M, 3)`` points in the frame to rotate from.
        target: ``(B, M, 3)`` corresponding points.
        weights: Optional ``(B, M)`` non-negative weights (uniform when ``None``).

    Returns:
        ``(B, 3, 3)`` rotations in ``source``'s dtype. Degenerate sets (all points equal)
        give some rotation, never a NaN.
    """
    if source.shape != target.shape or source.shape[-1] != 3 or source.dim() != 3:
        raise ValueError(
            f"source and target must both be (B, M, 3), got {tuple(source.shape)} and "
            f"{tuple(target.shape)}"
        )
    s, t = source.double(), target.double()
    w = torch.ones_like(s[..., 0]) if weights is None else weights.double()
    w = w / w.sum(dim=1, keepdim=True).clamp_min(1e-12)
    s = s - (w.unsqueeze(2) * s).sum(dim=1, keepdim=True)
    t = t - (w.unsqueeze(2) * t).sum(dim=1, keepdim=True)
    cross = (w.unsqueeze(2) * t).transpose(1, 2) @ s  # (B, 3, 3) = sum_m w t s^T
    u, _, vh = torch.linalg.svd(cross)
    sign = torch.linalg.det(u @ vh).sign()
    sign = torch.where(sign == 0, torch.ones_like(sign), sign)
    fix = torch.ones_like(cross[..., 0])
    fix[:, 2] = sign
    return (u * fix.unsqueeze(1) @ vh).to(source.dtype)
