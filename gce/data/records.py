"""What a dataset reader hands the sample builder: frames, their instances, and image IO.

A reader (:mod:`gce.data.housecat6d`, :mod:`gce.data.nocs`) turns a dataset root into
:class:`FrameRecord` objects: file paths, intrinsics and the frame's :class:`InstanceLabel`
list (ground truth, or detections at NOCS test time). Reading pixels is deferred to the
sample builder, which calls :func:`read_rgb`, :func:`read_depth_mm` and :func:`read_mask`.
Every read failure raises :class:`~gce.errors.DataError` naming the file.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from gce.errors import DataError
from gce.geometry.camera import Intrinsics

__all__ = [
    "FrameRecord",
    "InstanceLabel",
    "as_bbox",
    "check_intrinsics_fit",
    "layout_error",
    "read_depth_mm",
    "read_extra",
    "read_mask",
    "read_rgb",
]


def as_bbox(values: Any) -> tuple[int, int, int, int]:
    """The four ints ``(y1, x1, y2, x2)`` of a length-4 box."""
    y1, x1, y2, x2 = (int(v) for v in values)
    return y1, x1, y2, x2


@dataclasses.dataclass
class InstanceLabel:
    """One object of a frame.

    Attributes:
        mask_value: Pixel value of the object in the frame's id mask, or its channel index
            in a stacked boolean mask (NOCS segmentation results).
        category: 0-based class id.
        bbox: 2D box ``(y1, x1, y2, x2)`` in pixels.
        rotation: ``(3, 3)`` object-to-camera rotation (NaN for a detection without GT).
        translation: ``(3,)`` object centre in the camera frame, metres.
        size: ``(3,)`` metric box extents along the object's x, y, z.
        model_id: The CAD model's id (HouseCat6D ``<cat>-<name>``, NOCS model name).
        model_scale: Factor from the stored model cloud to metres (NOCS ``scales``; 1 for
            HouseCat6D, whose meshes are metric).
        score: Detection score (1.0 for ground truth used as oracle detection).
        gt_index: Index of this instance in the frame's GT list, or -1 for a detection.
    """

    mask_value: int
    category: int
    bbox: tuple[int, int, int, int]
    rotation: np.ndarray
    translation: np.ndarray
    size: np.ndarray
    model_id: str
    model_scale: float = 1.0
    score: float = 1.0
    gt_index: int = -1


@dataclasses.dataclass
class FrameRecord:
    """One RGB-D frame with its instances.

    Attributes:
        key: ``scene/frame`` identifier, unique within the dataset (e.g. ``test_scene1/000004``).
        split: ``train``, ``val`` or ``test``.
        rgb_path: Colour image (read as BGR, returned as RGB).
        depth_path: Depth image in millimetres (uint16, or NOCS 3-channel encoded).
        mask_path: Instance mask PNG (id in channel 2) or, with ``mask_kind="stack"``, the
            segmentation-results pickle holding ``pred_masks`` (H, W, N).
        intrinsics: Camera intrinsics.
        instances: The objects to build samples for (``None`` until the reader's
            ``load_labels`` fills them).
        gt: All ground-truth objects of the frame (also those filtered out as too small), for
            result files; the same list as ``instances`` when the instances are the GT.
        mask_kind: ``id_map`` (an object is ``mask == mask_value``) or ``stack``.
        extra_paths: Optional per-frame images keyed by name (e.g. ``parts``).
        handle_visibility: NOCS per-GT mug handle visibility (1 elsewhere).
    """

    key: str
    split: str
    rgb_path: Path
    depth_path: Path
    mask_path: Path
    intrinsics: Intrinsics
    instances: list[InstanceLabel] | None = None
    gt: list[InstanceLabel] | None = None
    mask_kind: Literal["id_map", "stack"] = "id_map"
    extra_paths: dict[str, Path] = dataclasses.field(default_factory=dict)
    handle_visibility: list[int] | None = None


def layout_error(expected: Path | str, what: str, fmt: str) -> DataError:
    """The one error for a missing root or a layout mismatch.

    Args:
        expected: The path that should exist.
        what: What it should hold.
        fmt: Dataset format name for the suggested ``gce data check`` call.

    Returns:
        A :class:`DataError` to raise.
    """
    return DataError(
        f"{expected}: expected {what}, but it is missing. Check that the dataset root points "
        f"at the {fmt} layout described in docs/datasets.md, and run "
        f"`gce data check <root> --format {fmt}` to list everything that is missing."
    )


def check_intrinsics_fit(intrinsics: Intrinsics, shape: tuple[int, ...], where: str) -> None:
    """Refuse intrinsics whose principal point lies outside an ``(H, W)`` image.

    Intrinsics of another resolution (a full-size K with resized images, or the reverse)
    back-project every pixel to the wrong ray without any other symptom.

    Raises:
        DataError: ``cx`` is not inside ``(0, W)`` or ``cy`` not inside ``(0, H)``.
    """
    height, width = int(shape[0]), int(shape[1])
    if 0.0 < intrinsics.cx < width and 0.0 < intrinsics.cy < height:
        return
    raise DataError(
        f"{where}: the principal point (cx, cy) = ({intrinsics.cx:g}, {intrinsics.cy:g}) lies "
        f"outside the {width}x{height} image, so the intrinsics belong to another image size. "
        "Use the camera matrix of this resolution (fx, fy, cx, cy scale with the resize factor)."
    )


def _imread(path: Path, flags: int) -> np.ndarray:
    image = cv2.imread(str(path), flags)
    if image is None:
        raise DataError(
            f"{path}: cannot read the image (missing, truncated or not an image). Re-download "
            "or re-generate this file, or set data.skip_bad: true to skip the sample."
        )
    return image


def read_rgb(path: Path) -> np.ndarray:
    """Read a colour image as ``(H, W, 3)`` uint8 RGB."""
    image = _imread(path, cv2.IMREAD_COLOR)
    return np.ascontiguousarray(image[:, :, ::-1])


def read_depth_mm(path: Path) -> np.ndarray:
    """Read a depth image in millimetres as ``(H, W)`` uint16.

    A single-channel 16-bit PNG is returned as is. A 3-channel 8-bit image is NOCS' encoded
    depth: ``256·G + R`` (OpenCV channels 1 and 2), with 32001 meaning "no depth" (set to 0,
    as SPD / DPDN / AG-Pose do). The channels are widened first (numpy 2 overflows otherwise).
    """
    depth = _imread(path, cv2.IMREAD_UNCHANGED)
    if depth.ndim == 3:
        depth16 = depth[:, :, 1].astype(np.int32) * 256 + depth[:, :, 2].astype(np.int32)
        depth16[depth16 == 32001] = 0
        return depth16.astype(np.uint16)
    if depth.ndim == 2 and depth.dtype == np.uint16:
        return depth
    raise DataError(
        f"{path}: unsupported depth image ({depth.dtype}, shape {depth.shape}); expected a "
        "single-channel uint16 PNG in millimetres or a NOCS 3-channel encoded depth."
    )


def read_mask(path: Path) -> np.ndarray:
    """Read an instance-id mask: channel 2 (red) of the PNG read as 3 channels, ``(H, W)``."""
    return np.ascontiguousarray(_imread(path, cv2.IMREAD_COLOR)[:, :, 2])


def read_extra(path: Path) -> np.ndarray:
    """Read an extra per-pixel map (e.g. ``parts/``) unchanged; a colour map gives channel 2."""
    image = _imread(path, cv2.IMREAD_UNCHANGED)
    if image.ndim == 3:
        image = image[:, :, 2]
    return np.ascontiguousarray(image)


@dataclasses.dataclass
class CheckReport:
    """Problems found by a reader's ``check``: counts per kind with a few example paths.

    Attributes:
        counts: Number of problems per kind (e.g. ``"missing depth image"``).
        examples: Up to ``max_examples`` offending paths per kind.
        checked: Number of items checked per kind (e.g. ``"frames"``: 120).
    """

    counts: dict[str, int] = dataclasses.field(default_factory=dict)
    examples: dict[str, list[str]] = dataclasses.field(default_factory=dict)
    checked: dict[str, int] = dataclasses.field(default_factory=dict)
    max_examples: int = 3

    def add(self, kind: str, where: Path | str, detail: str = "") -> None:
        """Record one problem of ``kind`` at ``where`` (with an optional detail)."""
        self.counts[kind] = self.counts.get(kind, 0) + 1
        examples = self.examples.setdefault(kind, [])
        if len(examples) < self.max_examples:
            examples.append(f"{where}{': ' + detail if detail else ''}")

    def count(self, what: str, n: int = 1) -> None:
        """Count ``n`` checked items of ``what``."""
        self.checked[what] = self.checked.get(what, 0) + n

    @property
    def ok(self) -> bool:
        """Whether no problem was found."""
        return not self.counts
