"""Rotation representations and the symmetric-class canonical rotation.

- 6D <-> matrix (Zhou et al., CVPR 2019: the first two columns, Gram-Schmidt);
- axis-angle <-> matrix (kornia);
- Euler ``Rx·Ry·Rz`` as AG-Pose's augmentation draws it
  (docs/reference-behaviour.md#in-model-3d-augmentation);
- uniformly random rotations;
- :func:`canonicalize_symmetric_y`: the max-trace member of the y-axis symmetry orbit
  ``{R·R_y(θ)}`` that AG-Pose uses as the training label of bottle / can / glass (HouseCat6D)
  and bottle / bowl / can (NOCS) (docs/reference-behaviour.md#symmetric-canonicalisation).

All functions take batched tensors ``(..., 3, 3)`` except :func:`canonicalize_symmetric_y`,
which also accepts a single numpy matrix (the sample builder runs in numpy).
"""

from __future__ import annotations

import math
from typing import overload

import numpy as np
import torch
from kornia.geometry.conversions import (
    axis_angle_to_rotation_matrix,
    rotation_matrix_to_axis_angle,
)
from torch import Tensor

__all__ = [
    "axis_angle_to_matrix",
    "canonicalize_symmetric_y",
    "euler_xyz_to_matrix",
    "matrix_to_axis_angle",
    "matrix_to_rotation_6d",
    "random_rotations",
    "rotation_6d_to_matrix",
    "rotation_about_y",
]


def rotation_6d_to_matrix(d6: Tensor) -> Tensor:
    """Map 6D rotation vectors ``(..., 6)`` (two stacked columns) to matrices ``(..., 3, 3)``.

    Args:
        d6: The first and second column of the rotation, concatenated: ``[c1, c2]``.

    Returns:
        Rotation matrices whose first column is ``c1`` normalised and whose second column is
        ``c2`` made orthonormal to it (Gram-Schmidt); the third is their cross product.
    """
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = torch.nn.functional.normalize(a1, dim=-1)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack((b1, b2, b3), dim=-1)


def matrix_to_rotation_6d(matrix: Tensor) -> Tensor:
    """Inverse of :func:`rotation_6d_to_matrix`: the first two columns, ``(..., 6)``."""
    return torch.cat((matrix[..., :, 0], matrix[..., :, 1]), dim=-1)


def axis_angle_to_matrix(axis_angle: Tensor) -> Tensor:
    """Rodrigues: axis-angle vectors ``(..., 3)`` (radians) to matrices ``(..., 3, 3)``."""
    shape = axis_angle.shape[:-1]
    return axis_angle_to_rotation_matrix(axis_angle.reshape(-1, 3)).reshape(*shape, 3, 3)


def matrix_to_axis_angle(matrix: Tensor) -> Tensor:
    """Rotation matrices ``(..., 3, 3)`` to axis-angle vectors ``(..., 3)`` (radians)."""
    shape = matrix.shape[:-2]
    return rotation_matrix_to_axis_angle(matrix.reshape(-1, 3, 3).contiguous()).reshape(*shape, 3)


def euler_xyz_to_matrix(angles: Tensor) -> Tensor:
    """``Rx(a0)·Ry(a1)·Rz(a2)`` for angles ``(..., 3)`` in radians (AG-Pose's augmentation)."""
    cos, sin = torch.cos(angles), torch.sin(angles)
    one, zero = torch.ones_like(cos[..., 0]), torch.zeros_like(cos[..., 0])
    rx = torch.stack(
        [one, zero, zero, zero, cos[..., 0], -sin[..., 0], zero, sin[..., 0], cos[..., 0]], -1
    )
    ry = torch.stack(
        [cos[..., 1], zero, sin[..., 1], zero, one, zero, -sin[..., 1], zero, cos[..., 1]], -1
    )
    rz = torch.stack(
        [cos[..., 2], -sin[..., 2], zero, sin[..., 2], cos[..., 2], zero, zero, zero, one], -1
    )
    shape = (*angles.shape[:-1], 3, 3)
    return rx.reshape(shape) @ ry.reshape(shape) @ rz.reshape(shape)


def rotation_about_y(theta: Tensor) -> Tensor:
    """Rotations ``R_y(θ)`` ``(..., 3, 3)`` about the object's y (symmetry) axis."""
    zeros = torch.zeros_like(theta)
    return euler_xyz_to_matrix(torch.stack((zeros, theta, zeros), dim=-1))


def random_rotations(
    n: int,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> Tensor:
    """``n`` rotations drawn uniformly from SO(3) (normalised Gaussian quaternions).

    Args:
        n: Number of rotations.
        generator: Optional torch generator for reproducible draws.
        dtype: Output dtype.
        device: Output device.

    Returns:
        ``(n, 3, 3)`` rotation matrices.
    """
    q = torch.randn(n, 4, generator=generator, dtype=torch.float64, device=device)
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    matrix = torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - z * w),
            2 * (x * z + y * w),
            2 * (x * y + z * w),
            1 - 2 * (x * x + z * z),
            2 * (y * z - x * w),
            2 * (x * z - y * w),
            2 * (y * z + x * w),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(n, 3, 3)
    return matrix.to(dtype)


@overload
def canonicalize_symmetric_y(rotation: np.ndarray) -> np.ndarray: ...
@overload
def canonicalize_symmetric_y(rotation: Tensor) -> Tensor: ...
def canonicalize_symmetric_y(rotation: np.ndarray | Tensor) -> np.ndarray | Tensor:
    """The member of ``{R·R_y(θ)}`` with maximum trace, as AG-Pose labels symmetric classes.

    ``R' = R·S`` with ``S = [[c, 0, -s], [0, 1, 0], [s, 0, c]]``, ``c ∝ R00 + R22`` and
    ``s ∝ R02 - R20`` (AG-Pose ``provider/*_dataset.py``). When both are zero (the y axis
    is flipped, every member has the same trace) ``R`` is returned unchanged.

    Args:
        rotation: One rotation ``(3, 3)`` as a numpy array, or a batch ``(..., 3, 3)`` tensor.

    Returns:
        The canonical rotation, same type, shape and dtype as the input.
    """
    if isinstance(rotation, np.ndarray):
        theta_x = float(rotation[0, 0] + rotation[2, 2])
        theta_y = float(rotation[0, 2] - rotation[2, 0])
        norm = math.sqrt(theta_x**2 + theta_y**2)
        if norm < 1e-12:
            return rotation.copy()
        c, s = theta_x / norm, theta_y / norm
        s_map = np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]], dtype=np.float64)
        return (rotation.astype(np.float64) @ s_map).astype(rotation.dtype)
    tx = rotation[..., 0, 0] + rotation[..., 2, 2]
    ty = rotation[..., 0, 2] - rotation[..., 2, 0]
    length = torch.sqrt(tx**2 + ty**2)
    degenerate = length < 1e-12
    tc = torch.where(degenerate, torch.ones_like(length), tx / length.clamp_min(1e-12))
    ts = torch.where(degenerate, torch.zeros_like(length), ty / length.clamp_min(1e-12))
    one, zero = torch.ones_like(tc), torch.zeros_like(tc)
    turn = torch.stack([tc, zero, -ts, zero, one, zero, ts, zero, tc], dim=-1)
    return rotation @ turn.reshape(*tc.shape, 3, 3)
