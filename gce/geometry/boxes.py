"""3D bounding boxes: corners, rigid/similarity transforms and the two 3D IoU variants.

The arithmetic follows NOCS_CVPR2019 ``utils.py`` (``get_3d_bbox``, ``transform_coordinates_3d``,
``compute_3d_iou_new``) operation by operation, batched, so that results are bit-identical to
the reference on the same machine (docs/reference-behaviour.md#iou-variants):

* corners are ``size / 2`` with signs in the order (+,+,+), (+,+,−), (−,+,+), (−,+,−),
  (+,−,+), (+,−,−), (−,−,+), (−,−,−) over (x, y, z), mapped by the full 4×4 ``[s·R | t]``;
* ``legacy`` IoU (NOCS issue #47, "axis-0"): the box "extent" is the max / min over the x, y, z
  coordinates *of each corner*, giving two 8-vectors; every published REAL275 / CAMERA25 IoU
  number uses it although it is not the IoU of any box;
* ``corrected`` IoU (CATRE): the true per-axis extents of the camera-frame corners, i.e. the
  IoU of the two axis-aligned bounding boxes of the transformed boxes;
* the symmetric search right-multiplies the *prediction's* matrix by 20 rotations about its own
  y axis, ``2πk/20``, and keeps the maximum starting from 0.

Batched operations keep the reference's dtype promotion (float32 inputs stay float32 where the
reference stays float32) and call the same numpy kernels (stacked ``matmul`` runs the same BLAS
call per matrix as the reference's 2-D ``@``), which is what makes them bit-exact.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

IoUVariant = Literal["legacy", "corrected"]

CORNER_SIGNS: np.ndarray = np.array(
    [
        [+1, +1, +1],
        [+1, +1, -1],
        [-1, +1, +1],
        [-1, +1, -1],
        [+1, -1, +1],
        [+1, -1, -1],
        [-1, -1, +1],
        [-1, -1, -1],
    ],
    dtype=np.int8,
)
"""Corner sign pattern of NOCS ``get_3d_bbox`` (row k = corner k, columns x, y, z)."""

SYMMETRY_STEPS = 20
"""Number of y rotations tried for symmetric classes in the reference IoU search."""


def box_corners(size: np.ndarray) -> np.ndarray:
    """Corners of an axis-aligned box centred at the origin, in the NOCS corner order.

    Args:
        size: (3,) full extents along x, y, z (or (N, 3) for N boxes).

    Returns:
        (8, 3) corner coordinates (or (N, 8, 3)), in the dtype of ``size / 2``.
    """
    half = np.asarray(size) / 2
    return np.where(CORNER_SIGNS > 0, half[..., None, :], -half[..., None, :])


def transform_points(RT: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a 4×4 homogeneous transform to points.

    Args:
        RT: (4, 4) matrix, e.g. ``[s·R | t]`` with last row ``[0, 0, 0, 1]``.
        pts: (N, 3) points.

    Returns:
        (N, 3) transformed points (divided by the homogeneous coordinate).
    """
    pts = np.asarray(pts)
    homogeneous = np.concatenate([pts, np.ones((pts.shape[0], 1), dtype=np.float32)], axis=1)
    out = homogeneous @ np.asarray(RT).T
    return out[:, :3] / out[:, 3:4]


def homogeneous_corners(sizes: np.ndarray) -> np.ndarray:
    """Homogeneous corner matrices in the reference's layout (N, 4, 8).

    Rows 0–2 hold x, y, z of the 8 corners, row 3 is ones (float32, as in NOCS
    ``transform_coordinates_3d``), so the dtype follows numpy promotion exactly as there.

    Args:
        sizes: (N, 3) box extents.

    Returns:
        (N, 4, 8) C-contiguous array.
    """
    corners = np.swapaxes(box_corners(sizes), -1, -2)  # (N, 3, 8)
    ones = np.ones((corners.shape[0], 1, corners.shape[2]), dtype=np.float32)
    return np.ascontiguousarray(np.concatenate([corners, ones], axis=1))


def transform_corners(RTs: np.ndarray, corners_h: np.ndarray) -> np.ndarray:
    """Map homogeneous corners by 4×4 matrices: ``(RT @ corners)[:3] / (RT @ corners)[3]``.

    Args:
        RTs: (..., 4, 4) transforms.
        corners_h: (..., 4, 8) homogeneous corners (broadcast against ``RTs``).

    Returns:
        (..., 3, 8) camera-frame corner coordinates.
    """
    out = np.matmul(RTs, corners_h)
    return out[..., :3, :] / out[..., 3:4, :]


def extents(corners: np.ndarray, variant: IoUVariant) -> tuple[np.ndarray, np.ndarray]:
    """The (min, max) "extent" vectors of camera-frame boxes for an IoU variant.

    Args:
        corners: (..., 3, 8) camera-frame corners.
        variant: ``"legacy"`` (max/min over x, y, z of each corner: two 8-vectors, NOCS axis 0)
            or ``"corrected"`` (per-axis extents over the corners: two 3-vectors).

    Returns:
        ``(mins, maxs)``, each (..., 8) for legacy or (..., 3) for corrected.
    """
    if variant == "legacy":
        return np.amin(corners, axis=-2), np.amax(corners, axis=-2)
    if variant == "corrected":
        return np.amin(corners, axis=-1), np.amax(corners, axis=-1)
    raise ValueError(f"unknown IoU variant {variant!r}; use 'legacy' or 'corrected'")


def iou_from_extents(
    min_1: np.ndarray, max_1: np.ndarray, min_2: np.ndarray, max_2: np.ndarray
) -> np.ndarray:
    """IoU of boxes given as extent vectors, elementwise over leading dimensions.

    Mirrors NOCS ``asymmetric_3d_iou``: the intersection is the product of the clipped overlaps
    (0 if any overlap is negative), the union the sum of the two volumes minus it.

    Args:
        min_1: (..., K) lower extents of the first boxes.
        max_1: (..., K) upper extents of the first boxes.
        min_2: (..., K) lower extents of the second boxes.
        max_2: (..., K) upper extents of the second boxes.

    Returns:
        (...) IoU values (NaN where the union is 0 or inputs are not finite).
    """
    overlap = np.minimum(max_1, max_2) - np.maximum(min_1, min_2)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        intersection = np.where(np.amin(overlap, axis=-1) < 0, 0, np.prod(overlap, axis=-1))
        union = np.prod(max_1 - min_1, axis=-1) + np.prod(max_2 - min_2, axis=-1) - intersection
        return intersection / union


def y_rotations(steps: int = SYMMETRY_STEPS) -> np.ndarray:
    """The reference's 4×4 rotations about y by ``2πk/steps``, k = 0..steps−1 (float64).

    Args:
        steps: Number of rotations.

    Returns:
        (steps, 4, 4) array, built with scalar ``np.cos`` / ``np.sin`` as the reference does.
    """
    mats = []
    for k in range(steps):
        theta = 2 * math.pi * k / float(steps)
        mats.append(
            np.array(
                [
                    [np.cos(theta), 0, np.sin(theta), 0],
                    [0, 1, 0, 0],
                    [-np.sin(theta), 0, np.cos(theta), 0],
                    [0, 0, 0, 1],
                ]
            )
        )
    return np.stack(mats)


def box_extents(
    RTs: np.ndarray, sizes: np.ndarray, variant: IoUVariant
) -> tuple[np.ndarray, np.ndarray]:
    """Extents of boxes ``(RT, size)`` for an IoU variant.

    Args:
        RTs: (N, 4, 4) ``[s·R | t]`` transforms.
        sizes: (N, 3) box extents in the frame where ``s·R`` applies.
        variant: IoU variant (see :func:`extents`).

    Returns:
        ``(mins, maxs)``, each (N, 8) legacy or (N, 3) corrected.
    """
    return extents(transform_corners(RTs, homogeneous_corners(sizes)), variant)


def symmetric_box_extents(
    RTs: np.ndarray, sizes: np.ndarray, variant: IoUVariant, steps: int = SYMMETRY_STEPS
) -> tuple[np.ndarray, np.ndarray]:
    """Extents of boxes rotated about their own y axis: ``RT @ R_y(2πk/steps)``.

    Args:
        RTs: (N, 4, 4) transforms.
        sizes: (N, 3) extents.
        variant: IoU variant.
        steps: Number of y rotations.

    Returns:
        ``(mins, maxs)``, each (N, steps, K).
    """
    rotated = np.matmul(RTs[:, None], y_rotations(steps)[None])  # (N, steps, 4, 4)
    corners_h = homogeneous_corners(sizes)[:, None]
    return extents(transform_corners(rotated, corners_h), variant)


def max_over_rotations(ious: np.ndarray) -> np.ndarray:
    """Reference ``max_iou = max(max_iou, iou)`` from 0 over the last axis (NaN never wins).

    Args:
        ious: (..., steps) IoU values for each rotation.

    Returns:
        (...) running maximum, starting from 0.
    """
    best = np.zeros(ious.shape[:-1], dtype=np.result_type(ious.dtype, np.float64))
    for k in range(ious.shape[-1]):
        value = ious[..., k]
        best = np.where(value > best, value, best)
    return best


def box_iou_3d(
    RT_1: np.ndarray,
    size_1: np.ndarray,
    RT_2: np.ndarray,
    size_2: np.ndarray,
    variant: IoUVariant = "legacy",
    symmetric: bool = False,
) -> float:
    """3D IoU of two boxes as the NOCS protocol computes it.

    Args:
        RT_1: (4, 4) transform of the first box (the prediction; it is the one rotated).
        size_1: (3,) extents of the first box.
        RT_2: (4, 4) transform of the second box (ground truth).
        size_2: (3,) extents of the second box.
        variant: ``"legacy"`` (axis-0, published numbers) or ``"corrected"`` (true extents).
        symmetric: Maximise over 20 rotations of the first box about its y axis.

    Returns:
        The IoU (float).
    """
    RT_1, size_1 = np.asarray(RT_1)[None], np.asarray(size_1)[None]
    min_2, max_2 = box_extents(np.asarray(RT_2)[None], np.asarray(size_2)[None], variant)
    if symmetric:
        min_1, max_1 = symmetric_box_extents(RT_1, size_1, variant)
        ious = iou_from_extents(min_1, max_1, min_2[:, None], max_2[:, None])
        return float(max_over_rotations(ious)[0])
    min_1, max_1 = box_extents(RT_1, size_1, variant)
    return float(iou_from_extents(min_1, max_1, min_2, max_2)[0])
