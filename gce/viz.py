"""Drawing poses on images: 3D boxes and object axes projected with the camera (OpenCV).

Used by ``gce data show`` (GT overlays to sanity-check a dataset conversion) and by the pose
task's qualitative figures (GT green, prediction red, as the paper's figures). Box corners
come from :func:`gce.geometry.boxes.box_corners` (the NOCS corner order); an edge joins two
corners that differ in one coordinate sign.
"""

from __future__ import annotations

import itertools

import cv2
import numpy as np

from gce.geometry.boxes import box_corners
from gce.geometry.camera import Intrinsics, project

__all__ = ["GT_COLOR", "PRED_COLOR", "box_edges", "draw_axes", "draw_box", "draw_pose"]

GT_COLOR = (0, 200, 0)
PRED_COLOR = (220, 30, 30)
_AXIS_COLORS = ((230, 40, 40), (40, 200, 40), (40, 80, 230))  # x red, y green, z blue (RGB)


def box_edges() -> list[tuple[int, int]]:
    """The 12 edges of :func:`box_corners` as corner index pairs."""
    signs = np.sign(box_corners(np.ones(3)))
    return [
        (i, j) for i, j in itertools.combinations(range(8), 2) if (signs[i] != signs[j]).sum() == 1
    ]


def _pixels(points_cam: np.ndarray, intrinsics: Intrinsics) -> np.ndarray | None:
    if (points_cam[:, 2] <= 1e-6).any():
        return None
    return np.round(project(points_cam, intrinsics)).astype(np.int32)


def draw_box(
    image: np.ndarray,
    intrinsics: Intrinsics,
    rotation: np.ndarray,
    translation: np.ndarray,
    size: np.ndarray,
    color: tuple[int, int, int] = GT_COLOR,
    thickness: int = 2,
) -> np.ndarray:
    """Draw the posed 3D box of metric ``size`` on an RGB ``image`` (in place; returned).

    Boxes with a corner behind the camera are not drawn.
    """
    corners = box_corners(np.asarray(size, dtype=np.float64)) @ np.asarray(rotation).T
    pixels = _pixels(corners + np.asarray(translation), intrinsics)
    if pixels is not None:
        for i, j in box_edges():
            cv2.line(
                image,
                tuple(map(int, pixels[i])),
                tuple(map(int, pixels[j])),
                color,
                thickness,
                cv2.LINE_AA,
            )
    return image


def draw_axes(
    image: np.ndarray,
    intrinsics: Intrinsics,
    rotation: np.ndarray,
    translation: np.ndarray,
    length: float,
    thickness: int = 2,
) -> np.ndarray:
    """Draw the object's x (red), y (green), z (blue) axes of ``length`` metres (in place)."""
    ends = np.vstack([np.zeros(3), np.eye(3) * length]) @ np.asarray(rotation).T
    pixels = _pixels(ends + np.asarray(translation), intrinsics)
    if pixels is not None:
        for axis in range(3):
            cv2.line(
                image,
                tuple(map(int, pixels[0])),
                tuple(map(int, pixels[axis + 1])),
                _AXIS_COLORS[axis],
                thickness,
                cv2.LINE_AA,
            )
    return image


def draw_pose(
    image: np.ndarray,
    intrinsics: Intrinsics,
    rotation: np.ndarray,
    translation: np.ndarray,
    size: np.ndarray,
    color: tuple[int, int, int] = GT_COLOR,
    label: str | None = None,
) -> np.ndarray:
    """Box, axes (half the largest extent) and an optional text label at the object centre."""
    draw_box(image, intrinsics, rotation, translation, size, color)
    draw_axes(image, intrinsics, rotation, translation, 0.5 * float(np.max(size)))
    if label:
        centre = _pixels(np.asarray(translation, dtype=np.float64)[None], intrinsics)
        if centre is not None:
            cv2.putText(
                image,
                label,
                tuple(map(int, centre[0])),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.4,
                color,
                1,
                cv2.LINE_AA,
            )
    return image
