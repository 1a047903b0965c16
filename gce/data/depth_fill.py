"""IP-Basic multiscale depth hole filling, as AG-Pose's ``fill_missing`` runs it.

Reproduces ``fill_in_multiscale`` of IP-Basic (Ku et al., CRV 2018) with the parameters
AG-Pose uses (AG-Pose ``utils/housecat6d_utils.py`` and ``utils/data_utils.py``):
depth in metres, ``max_depth = 3.0`` for the inversion, bins near ≤ 1 m < med ≤ 2 m < far
with cross kernels 7 / 5 / 3, a 5×5 closing, a 5×5 median, a 9×9 hole fill below each
column's top pixel, six masked 5×5 dilations, a median and a bilateral blur (σ 0.5 / 2.0),
then the inversion back. Applied to the full frame in training and at test.

The per-column "top mask" loops of the reference are vectorised; the output is identical.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["fill_in_multiscale", "fill_missing"]

_FULL_5 = np.ones((5, 5), np.uint8)
_FULL_9 = np.ones((9, 9), np.uint8)
_CROSS_3 = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], dtype=np.uint8)
_CROSS_5 = np.zeros((5, 5), np.uint8)
_CROSS_5[2, :] = 1
_CROSS_5[:, 2] = 1
_CROSS_7 = np.zeros((7, 7), np.uint8)
_CROSS_7[3, :] = 1
_CROSS_7[:, 3] = 1


def _below_top_mask(depths: np.ndarray) -> np.ndarray:
    """True at and below the first valid (> 0.01) pixel of each column."""
    valid = depths > 0.01
    top_row = np.argmax(valid, axis=0)  # 0 for an all-empty column, as in the reference
    rows = np.arange(depths.shape[0])[:, None]
    return rows >= top_row[None, :]


def fill_in_multiscale(depth_m: np.ndarray, max_depth: float = 3.0) -> np.ndarray:
    """Fill the holes of a depth map in metres (IP-Basic multiscale, bilateral blur).

    Args:
        depth_m: ``(H, W)`` depth in metres; 0 marks a missing value.
        max_depth: Inversion offset; depths beyond it are not filled reliably (AG-Pose: 3 m).

    Returns:
        The filled ``(H, W)`` float32 depth in metres.
    """
    depths_in = np.asarray(depth_m, dtype=np.float32)
    near = (depths_in > 0.01) & (depths_in <= 1.0)
    med = (depths_in > 1.0) & (depths_in <= 2.0)
    far = depths_in > 2.0

    inverted = depths_in.copy()
    valid = inverted > 0.01
    inverted[valid] = max_depth - inverted[valid]

    dilated_far = cv2.dilate(inverted * far, _CROSS_3)
    dilated_med = cv2.dilate(inverted * med, _CROSS_5)
    dilated_near = cv2.dilate(inverted * near, _CROSS_7)

    s2 = inverted.copy()
    for dilated in (dilated_far, dilated_med, dilated_near):
        hit = dilated > 0.01
        s2[hit] = dilated[hit]

    s3 = cv2.morphologyEx(s2, cv2.MORPH_CLOSE, _FULL_5)

    s4 = s3.copy()
    blurred = cv2.medianBlur(s3, 5)
    valid = s3 > 0.01
    s4[valid] = blurred[valid]

    top_mask = _below_top_mask(s4)
    empty = ~(s4 > 0.01) & top_mask
    dilated = cv2.dilate(s4, _FULL_9)
    s5 = s4.copy()
    s5[empty] = dilated[empty]

    top_mask = _below_top_mask(s5)
    s7 = s5.copy()
    for _ in range(6):
        empty = (s7 < 0.01) & top_mask
        dilated = cv2.dilate(s7, _FULL_5)
        s7[empty] = dilated[empty]

    blurred = cv2.medianBlur(s7, 5)
    valid = (s7 > 0.01) & top_mask
    s7[valid] = blurred[valid]
    blurred = cv2.bilateralFilter(s7, 5, 0.5, 2.0)
    s7[valid] = blurred[valid]

    out = s7.copy()
    valid = out > 0.01
    out[valid] = max_depth - out[valid]
    return out


def fill_missing(depth_mm: np.ndarray, max_depth: float = 3.0) -> np.ndarray:
    """AG-Pose's ``fill_missing(depth, 1000, 1)``: fill a millimetre depth map.

    Args:
        depth_mm: ``(H, W)`` depth in millimetres (uint16 or float), 0 = missing.
        max_depth: Inversion offset in metres (AG-Pose: 3.0).

    Returns:
        The filled depth in millimetres, float32 (not rounded, as in AG-Pose).
    """
    return fill_in_multiscale(np.asarray(depth_mm, dtype=np.float32) / 1000.0, max_depth) * 1000.0
