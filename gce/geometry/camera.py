"""Pinhole camera: intrinsics, back-projection of depth pixels and projection of 3D points.

The pixel convention is the one every HouseCat6D / NOCS loader uses
(docs/reference-behaviour.md#pixel-grid): column ``u``, row ``v``, no half-pixel offset,

    x = (u - cx)·z/fx,   y = (v - cy)·z/fy,   z = depth.

:func:`backproject` and :func:`project` accept numpy arrays or torch tensors (the sample
builder runs in numpy, the pose task on tensors) and return the same type.
"""

from __future__ import annotations

import dataclasses
from typing import TypeVar

import numpy as np
import torch

ArrayT = TypeVar("ArrayT", np.ndarray, torch.Tensor)

__all__ = ["Intrinsics", "backproject", "backproject_depth", "project"]


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels.

    Attributes:
        fx: Focal length along u (columns).
        fy: Focal length along v (rows).
        cx: Principal point column.
        cy: Principal point row.
    """

    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_matrix(cls, matrix: np.ndarray) -> Intrinsics:
        """Read ``fx, fy, cx, cy`` = ``K[0,0], K[1,1], K[0,2], K[1,2]`` of a 3×3 ``K``."""
        k = np.asarray(matrix, dtype=np.float64).reshape(3, 3)
        return cls(float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]))

    def matrix(self) -> np.ndarray:
        """The 3×3 camera matrix ``K`` (float64)."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )


def backproject(u: ArrayT, v: ArrayT, z: ArrayT, intrinsics: Intrinsics) -> ArrayT:
    """Back-project pixels ``(u, v)`` at depths ``z`` to camera-frame points ``(..., 3)``.

    Args:
        u: Pixel columns, any shape.
        v: Pixel rows, same shape.
        z: Depths (the unit of the result), same shape.
        intrinsics: Camera intrinsics.

    Returns:
        Points ``(..., 3)`` with the input's array type.
    """
    x = (u - intrinsics.cx) * z / intrinsics.fx
    y = (v - intrinsics.cy) * z / intrinsics.fy
    if isinstance(z, torch.Tensor):
        return torch.stack((x, y, z), dim=-1)
    return np.stack((x, y, z), axis=-1)


def backproject_depth(depth_m: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """Back-project a whole depth map ``(H, W)`` in metres to a point map ``(H, W, 3)``."""
    h, w = depth_m.shape
    v, u = np.mgrid[0:h, 0:w]
    return backproject(u.astype(np.float64), v.astype(np.float64), depth_m, intrinsics)


def project(points: ArrayT, intrinsics: Intrinsics) -> ArrayT:
    """Project camera-frame points ``(..., 3)`` to pixels ``(..., 2)`` as ``(u, v)``.

    Args:
        points: Points with positive z.
        intrinsics: Camera intrinsics.

    Returns:
        Pixel coordinates ``(u, v)`` (floats, no rounding), same array type as the input.
    """
    z = points[..., 2]
    u = points[..., 0] * intrinsics.fx / z + intrinsics.cx
    v = points[..., 1] * intrinsics.fy / z + intrinsics.cy
    if isinstance(points, torch.Tensor):
        return torch.stack((u, v), dim=-1)
    return np.stack((u, v), axis=-1)
