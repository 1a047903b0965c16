"""Drawing poses on images: 3D boxes and object axes projected with the camera (OpenCV).

Used by ``gce data show`` (GT overlays to sanity-check a dataset conversion), ``gce predict``
and the pose task's qualitative figures (GT green, prediction red, as the paper's figures; the
appendix's keypoints coloured by their NOCS error): :func:`draw_prediction_overlay`,
:func:`keypoint_nocs_error_overlay`, and :func:`validation_images` /
:func:`save_and_log_images` which the pose task calls at the end of a validation epoch. Box corners
come from :func:`gce.geometry.boxes.box_corners` (the NOCS corner order); an edge joins two
corners that differ in one coordinate sign.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gce.geometry.boxes import box_corners
from gce.geometry.camera import Intrinsics, project

__all__ = [
    "GT_COLOR",
    "PRED_COLOR",
    "box_edges",
    "draw_axes",
    "draw_box",
    "draw_pose",
    "draw_prediction_overlay",
    "keypoint_nocs_error_overlay",
    "save_and_log_images",
    "validation_images",
]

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


# ----------------------------------------------------------------------------- figures


def _as_intrinsics(K: Any) -> Intrinsics:
    return K if isinstance(K, Intrinsics) else Intrinsics.from_matrix(np.asarray(K))


def _pose_arrays(pose: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(R, t, size)`` of a pose dict (``R``/``t`` or ``rotation``/``translation`` keys)."""
    get = pose.get if isinstance(pose, dict) else lambda k, d=None: getattr(pose, k, d)
    rotation = get("R") if get("R") is not None else get("rotation")
    translation = get("t") if get("t") is not None else get("translation")
    return (
        np.asarray(rotation, dtype=np.float64).reshape(3, 3),
        np.asarray(translation, dtype=np.float64).reshape(3),
        np.asarray(get("size"), dtype=np.float64).reshape(3),
    )


def draw_prediction_overlay(
    rgb: np.ndarray,
    K: Any,
    gt_poses: Sequence[Any],
    pred_poses: Sequence[Any],
    labels: bool = True,
) -> np.ndarray:
    """GT boxes in green and predicted boxes (with axes) in red on a copy of ``rgb``.

    Args:
        rgb: ``(H, W, 3)`` uint8 RGB image.
        K: ``(3, 3)`` camera matrix or :class:`~gce.geometry.camera.Intrinsics`.
        gt_poses: Poses with ``R`` (or ``rotation``), ``t`` (or ``translation``), ``size``
            (dicts or objects such as :class:`~gce.data.records.InstanceLabel`).
        pred_poses: Predicted poses, same keys; a ``category`` key becomes the label.
        labels: Write predicted categories at the object centres.

    Returns:
        The new ``(H, W, 3)`` uint8 RGB image.
    """
    intrinsics = _as_intrinsics(K)
    image = np.ascontiguousarray(rgb, dtype=np.uint8).copy()
    for pose in gt_poses:
        rotation, translation, size = _pose_arrays(pose)
        if np.isfinite(rotation).all() and np.isfinite(translation).all():
            draw_box(image, intrinsics, rotation, translation, size, GT_COLOR)
    for pose in pred_poses:
        rotation, translation, size = _pose_arrays(pose)
        label = pose.get("category") if labels and isinstance(pose, dict) else None
        draw_pose(image, intrinsics, rotation, translation, size, PRED_COLOR, label)
    return image


def keypoint_nocs_error_overlay(
    rgb: np.ndarray,
    K: Any,
    keypoints: np.ndarray,
    keypoint_nocs: np.ndarray,
    rotation: np.ndarray,
    translation: np.ndarray,
    size: np.ndarray,
    max_error: float = 0.2,
    radius: int = 3,
) -> tuple[np.ndarray, np.ndarray]:
    """The appendix figure: keypoints on the image, coloured by their NOCS error.

    A keypoint's GT NOCS coordinate is ``(k − t) R / ‖s‖`` under the GT pose (the target of
    the NOCS loss); its error is the distance to the predicted one. Colours run from blue
    (0) to red (``max_error`` and above; OpenCV's JET map); a colour bar is drawn top left.

    Args:
        rgb: ``(H, W, 3)`` uint8 RGB image.
        K: Camera matrix or intrinsics.
        keypoints: ``(M, 3)`` keypoints in the camera frame, metres.
        keypoint_nocs: ``(M, 3)`` predicted NOCS coordinates of the keypoints.
        rotation: ``(3, 3)`` GT rotation.
        translation: ``(3,)`` GT translation.
        size: ``(3,)`` GT metric size.
        max_error: NOCS error mapped to the top colour.
        radius: Dot radius in pixels.

    Returns:
        ``(image, errors (M,))``.
    """
    intrinsics = _as_intrinsics(K)
    keypoints = np.asarray(keypoints, dtype=np.float64).reshape(-1, 3)
    rotation = np.asarray(rotation, dtype=np.float64)
    scale = max(float(np.linalg.norm(size)), 1e-12)
    target = (keypoints - np.asarray(translation, dtype=np.float64)) @ rotation / scale
    errors = np.linalg.norm(np.asarray(keypoint_nocs, dtype=np.float64) - target, axis=-1)
    levels = np.clip(errors / max_error * 255.0, 0, 255).astype(np.uint8)
    colours = cv2.applyColorMap(levels[:, None], cv2.COLORMAP_JET)[:, 0, ::-1]  # BGR -> RGB
    image = np.ascontiguousarray(rgb, dtype=np.uint8).copy()
    front = keypoints[:, 2] > 1e-6
    pixels = np.round(project(keypoints[front], intrinsics)).astype(np.int64)
    for (u, v), colour in zip(pixels, colours[front], strict=True):
        cv2.circle(image, (int(u), int(v)), radius, tuple(int(c) for c in colour), -1, cv2.LINE_AA)
    ramp = np.linspace(0, 255, 64, dtype=np.uint8)[None].repeat(6, 0)
    bar = cv2.applyColorMap(ramp, cv2.COLORMAP_JET)
    h, w = min(6, image.shape[0]), min(64, image.shape[1])
    image[:h, :w] = bar[:h, :w, ::-1]
    cv2.putText(
        image, f"0-{max_error:g}", (0, h + 10), cv2.FONT_HERSHEY_SIMPLEX, 0.3, (255, 255, 255), 1
    )
    return image, errors


def validation_images(
    predict_batch: Callable[[dict[str, Any]], Any],
    dataset: Any,
    frames: int,
    epoch: int,
    prepare: Callable[[dict[str, Any]], dict[str, Any]],
) -> dict[str, np.ndarray]:
    """Figures of the first ``frames`` frames of an evaluation :class:`PoseDataset`.

    For each frame: ``<scene>_<frame>_boxes`` (predicted red vs GT green boxes) and
    ``<scene>_<frame>_nocs`` (keypoints of the frame's objects coloured by NOCS error).

    Args:
        predict_batch: ``PoseTask.predict_batch`` (returns ``(network output, prediction)``).
        dataset: The validation dataset (``frames``, ``items``, ``frame_ground_truth``).
        frames: How many frames (the first ones in the dataset's order).
        epoch: Epoch whose sample draws to use (as the validation loop).
        prepare: Puts a collated batch on the model's device and applies the split's
            (test-time) transform, e.g. a DataModule's ``on_after_batch_transfer``.

    Returns:
        ``{name: (H, W, 3) uint8 RGB image}``.
    """
    import torch

    from gce.data.datasets import Skipped, collate
    from gce.data.records import read_rgb

    by_frame: dict[int, list[int]] = {}
    for index, (frame, _) in enumerate(dataset.items):
        if frame in by_frame or len(by_frame) < frames:
            by_frame.setdefault(frame, []).append(index)
    images: dict[str, np.ndarray] = {}
    for frame, indices in by_frame.items():
        record = dataset.frames[frame]
        samples = [dataset[(epoch, i)] for i in indices]
        samples = [s for s in samples if not isinstance(s, Skipped)]
        if not samples:
            continue
        with torch.no_grad():
            _, prediction = predict_batch(prepare(collate(samples)))
        rgb = read_rgb(record.rgb_path)
        gt = dataset.frame_ground_truth(record.key)
        preds = [
            {
                "R": prediction.rotation[i].double().cpu().numpy(),
                "t": prediction.translation[i].double().cpu().numpy(),
                "size": prediction.size[i].double().cpu().numpy(),
            }
            for i in range(len(samples))
        ]
        name = record.key.replace("/", "_")
        images[f"{name}_boxes"] = draw_prediction_overlay(rgb, record.intrinsics, gt, preds)
        nocs_image = rgb
        batch_gt = [(s["rotation"], s["translation"], s["size"]) for s in samples]
        for i, (rotation, translation, size) in enumerate(batch_gt):
            nocs_image, _ = keypoint_nocs_error_overlay(
                nocs_image,
                record.intrinsics,
                prediction.keypoints[i].double().cpu().numpy(),
                prediction.keypoint_nocs[i].double().cpu().numpy(),
                rotation.double().numpy(),
                translation.double().numpy(),
                size.double().numpy(),
            )
        images[f"{name}_nocs"] = nocs_image
    return images


def save_and_log_images(
    images: dict[str, np.ndarray], directory: str | Path, loggers: Sequence[Any], step: int
) -> list[Path]:
    """Write each image as ``directory/<name>.png`` and hand it to loggers with ``log_image``.

    Args:
        images: ``{name: RGB uint8 image}``.
        directory: Folder of the PNGs (created).
        loggers: Lightning loggers; those with a ``log_image`` method (wandb) get the images
            under ``val_images/<name>``.
        step: Logging step.

    Returns:
        The written files.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for name, image in images.items():
        path = directory / f"{name}.png"
        cv2.imwrite(str(path), np.ascontiguousarray(image[:, :, ::-1]))
        written.append(path)
    for logger in loggers:
        log_image = getattr(logger, "log_image", None)
        if callable(log_image):
            for name, image in images.items():
                log_image(key=f"val_images/{name}", images=[image], step=step)
    return written
