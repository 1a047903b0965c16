"""The AG-Pose sample builder: one object of one RGB-D frame → the pose network's input.

Follows AG-Pose provider/housecat6d_dataset.py and provider/nocs_dataset.py
(docs/reference-behaviour.md#crop-and-point-sampling): hole-filled depth
(:mod:`gce.data.depth_fill`), the square crop rule on the 2D box (side a multiple of 40, capped at
440, shifted into the image),
resized to 224 with bilinear interpolation and ImageNet-normalised; N masked pixels with
valid depth inside the crop, sampled with replacement when there are ≤ N (without otherwise),
back-projected in metres; training-time point jitter N(0, 1 mm) clipped to ±5 mm; each
point's pixel index in the resized crop; symmetric classes' rotation label replaced by the
max-trace member of its y-axis orbit (docs/reference-behaviour.md#symmetric-canonicalisation).

Randomness comes from a ``numpy.random.Generator`` the caller seeds from
``(seed, epoch, sample index)``, so a resumed run draws the same samples.

Batch format (after the default collate; ``B`` batch, ``N`` points, ``M`` model points,
``S`` crop side):

=================  ====================  ======================================================
key                shape / dtype         meaning
=================  ====================  ======================================================
``rgb``            (B,3,S,S) float32     RGB crop, ImageNet-normalised
``points``         (B,N,3) float32       observed points, metres (camera frame; after
                                         :mod:`gce.data.augment`, the augmented frame)
``choose``         (B,N) int64           row·S + col of each point in the resized crop
``category``       (B,) int64            0-based class id
``rotation``       (B,3,3) float32       GT object→camera rotation (symmetry-canonicalised)
``translation``    (B,3) float32         GT object centre, metres
``size``           (B,3) float32         GT metric box extents along object x, y, z
``model_points``   (B,M,3) float32       complete model cloud, canonical frame, **metres**:
                                         ``rotation @ m + translation`` lies on the object
``symmetric``      (B,) bool             class is symmetric about y
``instance_id``    (B,) int64            index in the training instance table, -1 if absent
``model_id``       list[str]             CAD model id
``image_key``      list[str]             ``scene/frame``
``gt_index``       (B,) int64            index in the frame's GT list, -1 for a detection
``score``          (B,) float32          detection score (1 for GT used as detection)
``visib_fract``    (B,) float32          GT visible fraction in [0, 1]; -1 when not given
``crop``           (B,4) int64           square crop window ``rmin, rmax, cmin, cmax``
``intrinsics``     (B,4) float32         ``fx, fy, cx, cy``
``index``          (B,) int64            dataset index of the sample
``epoch``          (B,) int64            epoch the sample was drawn for
``parts``          (B,1,S,S) int64       part-id crop, nearest-neighbour resized (only when
                                         the frame has a ``parts`` map, e.g. SynthCat)
``mix_part``       (B,) int64            NOCS ``camera+real`` training only: 0 CAMERA, 1 REAL
=================  ====================  ======================================================

After :meth:`PoseDataModule.on_after_batch_transfer` (:mod:`gce.data.augment`) the batch
also holds ``points_camera`` (B,N,3) (the un-augmented points), ``center`` (B,3) (the centroid
the network must subtract), ``aug_rotation`` (B,3,3), ``aug_scale`` (B,) and
``aug_translation`` (B,3) (identity when augmentation is off), and ``skipped`` (list[str],
samples left out with ``skip_bad``). Labels always stay in the camera frame.

The NOCS-normalised target of AG-Pose is ``(points - translation) @ rotation / ‖size‖``; the
model cloud in that frame is ``model_points / ‖size‖``. Detections without GT (NOCS test with
segmentation masks) carry NaN in ``rotation``, ``translation``, ``size`` and ``model_points``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import cv2
import numpy as np
import torch

from gce import safe_pickle
from gce.config.components.data import SampleConfig
from gce.data.depth_fill import fill_missing
from gce.data.records import (
    FrameRecord,
    InstanceLabel,
    check_intrinsics_fit,
    read_depth_mm,
    read_extra,
    read_mask,
    read_rgb,
)
from gce.errors import DataError
from gce.geometry.camera import backproject
from gce.geometry.rotations import canonicalize_symmetric_y

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "LoadedFrame",
    "SampleConfig",
    "build_sample",
    "get_bbox",
    "instance_pixels",
    "load_frame",
    "object_aware_mask",
]

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


def get_bbox(
    bbox: tuple[int, int, int, int],
    height: int,
    width: int,
    multiple: int = 40,
    cap: int = 440,
) -> tuple[int, int, int, int]:
    """AG-Pose's square crop window for a box ``(y1, x1, y2, x2)``.

    The side is ``(max(h, w) // multiple + 1) · multiple``, capped at ``cap`` (and at the
    image's shorter side); the square is centred on the box centre and shifted into the image.

    Returns:
        ``(rmin, rmax, cmin, cmax)`` with ``rmax - rmin == cmax - cmin``.
    """
    y1, x1, y2, x2 = (int(v) for v in bbox)
    window = min((max(y2 - y1, x2 - x1) // multiple + 1) * multiple, cap, height, width)
    half = window // 2
    cy, cx = (y1 + y2) // 2, (x1 + x2) // 2
    rmin, rmax, cmin, cmax = cy - half, cy - half + window, cx - half, cx - half + window
    if rmin < 0:
        rmin, rmax = 0, rmax - rmin
    if cmin < 0:
        cmin, cmax = 0, cmax - cmin
    if rmax > height:
        rmin, rmax = rmin - (rmax - height), height
    if cmax > width:
        cmin, cmax = cmin - (cmax - width), width
    return rmin, rmax, cmin, cmax


@dataclasses.dataclass
class LoadedFrame:
    """The pixels of one frame, read once and shared by its instances.

    Attributes:
        record: The frame.
        rgb: ``(H, W, 3)`` uint8 RGB.
        depth_mm: ``(H, W)`` float32 depth in millimetres, hole-filled when asked for.
        mask: ``(H, W)`` id map, or ``(H, W, K)`` boolean stack (``record.mask_kind``).
        extras: Extra maps by name, ``(H, W)``.
    """

    record: FrameRecord
    rgb: np.ndarray
    depth_mm: np.ndarray
    mask: np.ndarray
    extras: dict[str, np.ndarray]


def load_frame(record: FrameRecord, config: SampleConfig) -> LoadedFrame:
    """Read a frame's colour, depth (hole-filled), mask and extra maps.

    Raises:
        DataError: A file is missing or unreadable, the images disagree in size, or the
            intrinsics do not fit the image size.
    """
    rgb = read_rgb(record.rgb_path)
    depth = read_depth_mm(record.depth_path)
    if record.mask_kind == "stack":
        data = safe_pickle.load(record.mask_path)
        key = "pred_masks" if "pred_masks" in data else "pred_mask"
        if key not in data:
            raise DataError(f"{record.mask_path}: no 'pred_masks' in the segmentation results.")
        mask = np.asarray(data[key]).astype(bool)
        if mask.ndim == 2:
            mask = mask[:, :, None]
    else:
        mask = read_mask(record.mask_path)
    extras = {
        name: read_extra(path)
        for name, path in record.extra_paths.items()
        if name in config.extra_channels
    }
    shape = rgb.shape[:2]
    check_intrinsics_fit(record.intrinsics, shape, f"{record.key} ({record.rgb_path})")
    for name, image in (("depth", depth), ("mask", mask), *extras.items()):
        if image.shape[:2] != shape:
            raise DataError(
                f"{record.key}: the {name} image is {image.shape[:2]} but the colour image is "
                f"{shape}; the files of this frame do not belong together."
            )
    depth_mm = fill_missing(depth) if config.fill_depth else depth.astype(np.float32)
    return LoadedFrame(record, rgb, depth_mm, mask, extras)


def instance_pixels(
    frame: LoadedFrame, instance: InstanceLabel, config: SampleConfig
) -> tuple[tuple[int, int, int, int], np.ndarray]:
    """The crop window of an instance and the flat in-crop indices of its valid pixels.

    Valid = inside the instance mask and with depth > 0 (after filling).
    """
    height, width = frame.depth_mm.shape
    rmin, rmax, cmin, cmax = get_bbox(
        instance.bbox, height, width, config.crop_multiple, config.crop_max
    )
    if frame.record.mask_kind == "stack":
        inst_mask = frame.mask[rmin:rmax, cmin:cmax, instance.mask_value]
    else:
        inst_mask = frame.mask[rmin:rmax, cmin:cmax] == instance.mask_value
    valid = inst_mask & (frame.depth_mm[rmin:rmax, cmin:cmax] > 0)
    return (rmin, rmax, cmin, cmax), np.flatnonzero(valid)


def _resize(image: np.ndarray, side: int, interpolation: int) -> np.ndarray:
    return cv2.resize(np.ascontiguousarray(image), (side, side), interpolation=interpolation)


def build_sample(
    frame: LoadedFrame,
    instance: InstanceLabel,
    rng: np.random.Generator,
    config: SampleConfig,
    train: bool,
    model_points: np.ndarray | None = None,
    symmetric: bool = False,
    instance_id: int = -1,
) -> dict[str, Any]:
    """Build one sample (see the module docstring for the keys).

    Args:
        frame: The loaded frame.
        instance: The object to sample.
        rng: Generator seeded from (seed, epoch, index) by the caller.
        config: Sample options.
        train: Training sample (point jitter on when ``config.point_jitter``).
        model_points: The instance's model cloud in the stored frame (scaled to metres by
            ``instance.model_scale`` here), or ``None``.
        symmetric: The class is symmetric about y.
        instance_id: Index of the instance in the training instance table (-1: not there).

    Returns:
        A dict of tensors, strings and ints.

    Raises:
        DataError: The instance has no valid pixel in its crop.
    """
    (rmin, rmax, cmin, cmax), choose = instance_pixels(frame, instance, config)
    if len(choose) == 0:
        raise DataError(
            f"{frame.record.key}: instance {instance.mask_value} has no pixel with valid depth "
            "inside its crop."
        )
    n = config.num_points
    picked = rng.choice(len(choose), n, replace=len(choose) <= n)
    choose = choose[picked]
    side = cmax - cmin
    rows, cols = choose // side, choose % side
    intr = frame.record.intrinsics
    z = frame.depth_mm[rmin + rows, cmin + cols].astype(np.float64) / 1000.0
    points = backproject(
        (cmin + cols).astype(np.float64), (rmin + rows).astype(np.float64), z, intr
    )
    if train and config.point_jitter:
        points = points + np.clip(0.001 * rng.standard_normal(points.shape), -0.005, 0.005)

    s = config.image_size
    rgb = _resize(frame.rgb[rmin:rmax, cmin:cmax], s, cv2.INTER_LINEAR).astype(np.float32)
    # float32 throughout (NEP 50); the astype only tells the type checker so
    rgb = ((rgb / 255.0 - IMAGENET_MEAN) / IMAGENET_STD).astype(np.float32, copy=False)
    ratio = s / side
    choose_crop = (np.floor(rows * ratio) * s + np.floor(cols * ratio)).astype(np.int64)

    rotation = instance.rotation.astype(np.float32)
    if symmetric and config.symmetric_canonical and np.isfinite(rotation).all():
        rotation = canonicalize_symmetric_y(rotation)

    sample: dict[str, Any] = {
        "rgb": torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1))),
        "points": torch.from_numpy(points.astype(np.float32)),
        "choose": torch.from_numpy(choose_crop),
        "category": torch.tensor(instance.category, dtype=torch.int64),
        "rotation": torch.from_numpy(rotation),
        "translation": torch.from_numpy(instance.translation.astype(np.float32)),
        "size": torch.from_numpy(instance.size.astype(np.float32)),
        "symmetric": torch.tensor(symmetric),
        "instance_id": torch.tensor(instance_id, dtype=torch.int64),
        "model_id": instance.model_id,
        "image_key": frame.record.key,
        "gt_index": torch.tensor(instance.gt_index, dtype=torch.int64),
        "score": torch.tensor(instance.score, dtype=torch.float32),
        "visib_fract": torch.tensor(  # -1: the dataset does not give it
            -1.0 if instance.visib_fract is None else instance.visib_fract, dtype=torch.float32
        ),
        "crop": torch.tensor([rmin, rmax, cmin, cmax], dtype=torch.int64),
        "intrinsics": torch.tensor([intr.fx, intr.fy, intr.cx, intr.cy], dtype=torch.float32),
    }
    if config.model_points:
        if model_points is None:
            cloud = np.full((config.model_points, 3), np.nan, dtype=np.float32)
        else:
            cloud = (model_points * instance.model_scale).astype(np.float32)
        sample["model_points"] = torch.from_numpy(cloud)
    for name, image in frame.extras.items():
        crop = _resize(image[rmin:rmax, cmin:cmax], s, cv2.INTER_NEAREST)
        sample[name] = torch.from_numpy(crop.astype(np.int64)).unsqueeze(0)
    return sample


def object_aware_mask(
    points: torch.Tensor,
    rotation: torch.Tensor,
    translation: torch.Tensor,
    size: torch.Tensor,
    model_points: torch.Tensor,
    threshold: float = 0.1,
) -> torch.Tensor:
    """AG-Pose's ``pc_mask`` (NOCS ``obj_aware`` recon loss), batched.

    ``qo = (p − t)·R / ‖s‖`` are the observed points in NOCS units; a point is kept when its
    nearest model point (``model_points / ‖s‖``) is closer than ``threshold``.

    Args:
        points: ``(B, N, 3)`` observed points, camera frame (``points_camera``).
        rotation: ``(B, 3, 3)`` GT rotation.
        translation: ``(B, 3)`` GT translation.
        size: ``(B, 3)`` GT metric size.
        model_points: ``(B, M, 3)`` metric model cloud (``model_points`` of the batch).
        threshold: Outlier distance in NOCS units (AG-Pose config: 0.1).

    Returns:
        ``(B, N)`` boolean mask.
    """
    scale = size.norm(dim=-1).clamp_min(1e-8)[:, None, None]
    qo = (points - translation[:, None, :]) @ rotation / scale
    nearest = torch.cdist(qo, model_points / scale).min(dim=-1).values
    return nearest < threshold
