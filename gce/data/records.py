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
    "check_depth_png",
    "check_intrinsics",
    "check_intrinsics_fit",
    "decode_depth_mm",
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
        visib_fract: Visible fraction in [0, 1] (visible mask pixels over the pixels of the
            unoccluded render, as BOP's ``visib_fract``), or None when the dataset does not
            give it: SynthCat labels carry it; the real HouseCat6D and NOCS labels do not, and
            computing it would need a per-frame render of every model (not done).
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
    visib_fract: float | None = None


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


FIELD_OF_VIEW_DEGREES = (1.0, 170.0)
"""The fields of view a pinhole camera of gce's inputs may have (per image axis)."""


def check_intrinsics(intrinsics: Intrinsics, where: str) -> None:
    """Refuse intrinsics that no camera has: a value not finite, or ``fx``/``fy`` not positive.

    Readers call it when they parse intrinsics (``gce data check`` reports it); with the
    image size known, :func:`check_intrinsics_fit` adds the checks that need it. A zero or NaN
    focal length otherwise surfaces much later as a non-finite training loss.

    Raises:
        DataError: Naming ``where``, the values, and the fix.
    """
    values = {"fx": intrinsics.fx, "fy": intrinsics.fy, "cx": intrinsics.cx, "cy": intrinsics.cy}
    bad = [name for name, value in values.items() if not np.isfinite(value)]
    bad += [name for name in ("fx", "fy") if name not in bad and not values[name] > 0]
    if bad:
        shown = ", ".join(f"{name} = {value:g}" for name, value in values.items())
        raise DataError(
            f"{where}: impossible camera intrinsics ({shown}): {', '.join(bad)} must be "
            "finite, and fx, fy positive focal lengths in pixels. Give the camera matrix K of "
            "this camera ([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])."
        )


def check_intrinsics_fit(intrinsics: Intrinsics, shape: tuple[int, ...], where: str) -> None:
    """The one intrinsics sanity check for an ``(H, W)`` image, used by readers and predict.

    :func:`check_intrinsics`, then: the focal lengths give a field of view inside
    :data:`FIELD_OF_VIEW_DEGREES` (``fx = 1e-9`` would put objects 10^10 m away), and the
    principal point lies inside the image (intrinsics of another resolution, a full-size K
    with resized images or the reverse, back-project every pixel to the wrong ray without any
    other symptom).

    Raises:
        DataError: Naming ``where``, what is wrong and how to fix it.
    """
    check_intrinsics(intrinsics, where)
    height, width = int(shape[0]), int(shape[1])
    low, high = (np.radians(d) / 2 for d in FIELD_OF_VIEW_DEGREES)
    for name, focal, size in (("fx", intrinsics.fx, width), ("fy", intrinsics.fy, height)):
        smallest, largest = size / (2 * np.tan(high)), size / (2 * np.tan(low))
        if not smallest <= focal <= largest:
            fov = float(np.degrees(2 * np.arctan(size / (2 * focal))))
            raise DataError(
                f"{where}: {name} = {focal:g} pixels gives a {fov:.4g}° field of view over the "
                f"{size}-pixel image; a camera's lies between {FIELD_OF_VIEW_DEGREES[0]:g}° and "
                f"{FIELD_OF_VIEW_DEGREES[1]:g}° ({name} between {smallest:.3g} and "
                f"{largest:.3g}). Check the units of the camera matrix (pixels, not metres or "
                "normalised) and that it belongs to this image size."
            )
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


_DEPTH_FORMATS = (
    "a single-channel 16-bit PNG in millimetres, or NOCS' 3-channel 8-bit encoded depth (256·G + R)"
)


def _depth_error(path: Path, found: str) -> DataError:
    ambiguous = (
        " A 3-channel 16-bit image is ambiguous (millimetres in every channel, or a NOCS "
        "encoding widened to 16 bits?), so gce does not guess: write the depth as one channel "
        "(e.g. cv2.imwrite(path, depth_mm.astype(np.uint16)))."
        if found.startswith("uint16, 3")
        else ""
    )
    return DataError(
        f"{path}: unsupported depth image ({found}); gce reads {_DEPTH_FORMATS}.{ambiguous}"
    )


def decode_depth_mm(depth: np.ndarray, path: Path) -> np.ndarray:
    """Decode a depth image as read by ``cv2.IMREAD_UNCHANGED`` into ``(H, W)`` uint16 mm.

    The encoding is chosen by dtype *and* channel count, never by the channel count alone:
    ``uint16`` with one channel is millimetres; ``uint8`` with 3 channels is NOCS' encoded
    depth, ``256·G + R`` (OpenCV channels 1 and 2), with 32001 meaning "no depth" (set to 0, as
    SPD / DPDN / AG-Pose do; the channels are widened first, numpy 2 overflows otherwise).
    Everything else is refused. This deviates from the NOCS loader (``load_depth`` in NOCS
    ``utils.py``), which decodes *any* 3-channel image as the 8-bit encoding, so a 3-channel
    16-bit PNG gave depths off by a factor (docs/datasets.md, "Depth images").

    Raises:
        DataError: Another dtype or channel count, naming the file and what was found.
    """
    channels = 1 if depth.ndim == 2 else depth.shape[2]
    if depth.dtype == np.uint16 and channels == 1:
        return depth.reshape(depth.shape[:2])
    if depth.dtype == np.uint8 and channels == 3:
        depth16 = depth[:, :, 1].astype(np.int32) * 256 + depth[:, :, 2].astype(np.int32)
        depth16[depth16 == 32001] = 0
        return depth16.astype(np.uint16)
    raise _depth_error(path, f"{depth.dtype}, {channels} channel(s), shape {depth.shape}")


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}  # IHDR colour type -> channels


def check_depth_png(path: Path) -> None:
    """Check a depth PNG's format from its header alone (26 bytes: fast for a whole dataset).

    Raises:
        DataError: Not a PNG, or a bit depth / channel count :func:`decode_depth_mm` refuses.
    """
    with path.open("rb") as handle:
        header = handle.read(26)
    if len(header) < 26 or not header.startswith(_PNG_SIGNATURE) or header[12:16] != b"IHDR":
        raise DataError(f"{path}: not a PNG file; gce reads {_DEPTH_FORMATS}.")
    bits, colour = header[24], header[25]
    channels = _PNG_CHANNELS.get(colour, 0)
    if colour == 3:
        raise _depth_error(path, "a palette PNG")
    if (bits, channels) not in ((16, 1), (8, 3)):
        raise _depth_error(path, f"uint{bits}, {channels} channel(s)")


def read_depth_mm(path: Path) -> np.ndarray:
    """Read a depth image in millimetres as ``(H, W)`` uint16 (see :func:`decode_depth_mm`)."""
    return decode_depth_mm(_imread(path, cv2.IMREAD_UNCHANGED), path)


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
