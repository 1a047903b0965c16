"""Pose and size of the objects in your own RGB-D frame: :func:`load_model` and :class:`PoseModel`.

A model file written by ``gce export`` (:mod:`gce.delivery.export`) is rebuilt into the
network it was trained as; :meth:`PoseModel.predict` turns one RGB-D frame, its camera matrix
and one mask per object into the network's samples with the dataset's own sample builder
(:func:`gce.data.sample.build_sample`: hole-filled depth, AG-Pose's square crop rule,
back-projection, the N-point choice; docs/reference-behaviour.md#crop-and-point-sampling), batches
them on the model's device
without augmentation (the test-time path of :mod:`gce.data.augment`) and returns camera-frame
poses, as the pose task's test step does (paper §3.4).

The only per-call randomness is the choice of N of an object's pixels; it comes from one
``numpy.random.Generator`` per object, seeded ``(seed, object index)`` unless given.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from gce.errors import UserError

__all__ = ["PoseModel", "load_model", "mask_bbox", "masks_to_stack"]


def mask_bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    """Tight box ``(y1, x1, y2, x2)`` of a boolean mask, exclusive end (NOCS, SynthCat)."""
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    return int(rows[0]), int(cols[0]), int(rows[-1]) + 1, int(cols[-1]) + 1


def masks_to_stack(
    masks: Sequence[np.ndarray] | np.ndarray,
    categories: Sequence[str] | Mapping[int, str],
    shape: tuple[int, int],
    where: str = "masks",
) -> tuple[np.ndarray, list[str], list[int]]:
    """Turn per-object boolean masks, or an instance-id map with labels, into a mask stack.

    Args:
        masks: A list of ``(H, W)`` boolean masks (one per entry of ``categories``), or one
            ``(H, W)`` integer instance map.
        categories: With boolean masks, one category per mask. With an instance map, a
            ``{instance id: category}`` mapping, or a list whose i-th entry is id ``i + 1``.
        shape: ``(H, W)`` of the frame.
        where: Name of the masks' source for error messages.

    Returns:
        ``(stack (H, W, K) bool, category names, instance ids)``; the id of a boolean mask is
        its 1-based position.

    Raises:
        UserError: Sizes disagree, a mask is empty, or masks and categories do not pair up.
    """
    if isinstance(masks, np.ndarray) and masks.ndim == 2 and masks.dtype != bool:
        labels = (
            dict(categories)
            if isinstance(categories, Mapping)
            else {i + 1: c for i, c in enumerate(categories)}
        )
        if masks.shape != shape:
            raise UserError(f"{where}: the instance map is {masks.shape}, the frame is {shape}.")
        ids = sorted(int(i) for i in labels)
        if ids and ids[0] <= 0:
            raise UserError(
                f"{where}: instance id {ids[0]} is labelled {labels[ids[0]]!r}, but id 0 is the "
                "background of an instance map (and ids are positive); object ids start at 1."
            )
        layers = [masks == i for i in ids]
        names = [str(labels[i]) for i in ids]
    else:
        layers = [np.asarray(m) for m in masks]
        if isinstance(categories, Mapping) or len(categories) != len(layers):
            raise UserError(
                f"{where}: {len(layers)} masks but {len(categories)} categories; give one "
                "category per mask (or an integer instance map with an id → category mapping)."
            )
        names, ids = [str(c) for c in categories], list(range(1, len(layers) + 1))
    if not layers:
        raise UserError(f"{where}: no object to predict (no mask given).")
    for i, layer in zip(ids, layers, strict=True):
        if layer.shape != shape:
            raise UserError(f"{where}: mask of object {i} is {layer.shape}, the frame is {shape}.")
        if not layer.any():
            raise UserError(
                f"{where}: the mask of object {i} is empty; remove it from the labels or fix the "
                "mask."
            )
    stack = np.stack([layer.astype(bool) for layer in layers], axis=-1)
    return stack, names, ids


def _intrinsics(K: Any, where: str) -> Any:
    from gce.data.records import check_intrinsics
    from gce.geometry.camera import Intrinsics

    if isinstance(K, Intrinsics):
        intrinsics = K
    else:
        k = np.asarray(K, dtype=np.float64)
        if k.shape == (4,):
            intrinsics = Intrinsics(*map(float, k))
        elif k.shape == (3, 3):
            intrinsics = Intrinsics.from_matrix(k)
        else:
            raise UserError(
                f"{where}: the camera matrix must be a 3×3 K (or fx fy cx cy), got shape {k.shape}."
            )
    check_intrinsics(intrinsics, where)
    return intrinsics


FLOAT_DEPTH_MAX_METRES = 20.0
"""A float depth whose median exceeds this is not in metres (millimetres, most likely)."""


def depth_to_mm(depth: np.ndarray, depth_scale: float = 1000.0, where: str = "depth") -> np.ndarray:
    """Depth in millimetres (float32) from integer units (``depth_scale`` per metre) or metres.

    Raises:
        UserError: The depth is not 2-D, has no valid (> 0) value, the scale is not positive,
            or a float depth is not in metres (its median beyond 20 m).
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise UserError(f"{where}: depth must be an (H, W) image, got shape {depth.shape}.")
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise UserError(
            f"{where}: the depth scale must be a positive number of depth units per metre "
            f"(1000 for millimetres), got {depth_scale}."
        )
    if np.issubdtype(depth.dtype, np.floating):
        valid = depth[np.isfinite(depth) & (depth > 0)]
        if valid.size and float(np.median(valid)) > FLOAT_DEPTH_MAX_METRES:
            raise UserError(
                f"{where}: a float depth is read as metres, but its median is "
                f"{float(np.median(valid)):g} m, beyond the {FLOAT_DEPTH_MAX_METRES:g} m any "
                "RGB-D camera measures: it looks like millimetres. Divide it by 1000, or save it "
                "as a uint16 PNG in millimetres."
            )
        mm = depth.astype(np.float32) * np.float32(1000.0)  # float input is metres
    elif depth_scale == 1000.0:
        mm = depth.astype(np.float32)
    else:
        mm = depth.astype(np.float32) * np.float32(1000.0 / depth_scale)
    mm = np.where(np.isfinite(mm), mm, 0).astype(np.float32)
    if not (mm > 0).any():
        raise UserError(
            f"{where}: every depth value is zero (or invalid); give a depth image in "
            "millimetres (uint16, or set --depth-scale) or in metres (float)."
        )
    return mm


@dataclasses.dataclass
class PoseModel:
    """A trained GCE-Pose network with what it needs to predict on raw RGB-D frames.

    Attributes:
        network: The :class:`~gce.models.gce_pose.GCEPoseNet`, in eval mode.
        categories: Class names in id order.
        sample_config: How samples are built (the recipe's data options, no model cloud).
        info: The model file's metadata (recipe YAML, plugin versions, source, test metrics).
    """

    network: Any
    categories: list[str]
    sample_config: Any
    info: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def device(self) -> torch.device:
        """Where the network's weights live."""
        return next(self.network.parameters()).device

    def to(self, device: str | torch.device) -> PoseModel:
        """Move the network to ``device`` (returns self)."""
        self.network.to(device)
        return self

    def category_id(self, name: str, where: str = "categories") -> int:
        """The class id of ``name``.

        Raises:
            UserError: The model was not trained on that class.
        """
        if name not in self.categories:
            raise UserError(
                f"{where}: category {name!r} is not one of this model's classes "
                f"{self.categories}; name one of them, or use a model trained on that class."
            )
        return self.categories.index(name)

    def samples(
        self,
        rgb: np.ndarray,
        depth: np.ndarray,
        K: Any,
        masks: Sequence[np.ndarray] | np.ndarray,
        categories: Sequence[str] | Mapping[int, str],
        depth_scale: float = 1000.0,
        seed: int = 0,
        generators: Sequence[np.random.Generator] | None = None,
        name: str = "frame",
    ) -> tuple[list[dict[str, Any]], list[str], list[int]]:
        """Build the network's samples of one frame (see :meth:`predict` for the arguments).

        Returns:
            ``(samples, category names, instance ids)``, one entry per object.
        """
        from gce.data.depth_fill import fill_missing
        from gce.data.records import FrameRecord, InstanceLabel, check_intrinsics_fit
        from gce.data.sample import LoadedFrame, build_sample

        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise UserError(
                f"{name}: the colour image must be (H, W, 3) uint8 RGB, got {rgb.shape} "
                f"{rgb.dtype}."
            )
        shape = rgb.shape[:2]
        depth_mm = depth_to_mm(depth, depth_scale, f"{name} (depth)")
        if depth_mm.shape != shape:
            raise UserError(
                f"{name}: the depth image is {depth_mm.shape} but the colour image is {shape}; "
                "they must be registered frames of the same size."
            )
        intrinsics = _intrinsics(K, f"{name} (intrinsics)")
        stack, names, ids = masks_to_stack(masks, categories, shape, f"{name} (masks)")
        class_ids = [
            self.category_id(c, f"{name} (object {i})") for c, i in zip(names, ids, strict=True)
        ]
        check_intrinsics_fit(intrinsics, shape, f"{name} (intrinsics)")
        config = self.sample_config
        record = FrameRecord(
            key=name,
            split="predict",
            rgb_path=Path(name),
            depth_path=Path(name),
            mask_path=Path(name),
            intrinsics=intrinsics,
            mask_kind="stack",
        )
        filled = fill_missing(depth_mm) if config.fill_depth else depth_mm
        frame = LoadedFrame(record, np.ascontiguousarray(rgb), filled, stack, {})
        if generators is not None and len(generators) != len(ids):
            raise ValueError(f"{len(generators)} generators for {len(ids)} objects")
        samples = []
        for k, (class_id, instance_id) in enumerate(zip(class_ids, ids, strict=True)):
            instance = InstanceLabel(
                mask_value=k,
                category=class_id,
                bbox=mask_bbox(stack[:, :, k]),
                rotation=np.full((3, 3), np.nan, np.float32),
                translation=np.full(3, np.nan, np.float32),
                size=np.full(3, np.nan, np.float32),
                model_id="",
            )
            rng = generators[k] if generators is not None else np.random.default_rng([seed, k])
            try:
                samples.append(build_sample(frame, instance, rng, config, train=False))
            except UserError as error:
                raise UserError(
                    f"{name}: object {instance_id} ({names[k]}): {error} Its mask must cover "
                    "pixels with valid depth."
                ) from None
        return samples, names, ids

    @torch.no_grad()
    def forward_samples(self, samples: list[dict[str, Any]]) -> dict[str, Tensor]:
        """Run the network on built samples; camera-frame ``rotation``, ``translation``, ``size``.

        Also returns ``keypoints`` (camera frame) and ``keypoint_nocs`` for figures.
        """
        from torch.utils.data import default_collate

        from gce.data.augment import AugmentConfig, BatchAugmenter, pose_to_camera

        device = self.device
        batch = {
            k: v.to(device) if isinstance(v, Tensor) else v
            for k, v in default_collate(samples).items()
        }
        batch = BatchAugmenter(AugmentConfig.off())(batch)  # centre + identity transform
        out = self.network.forward_batch(batch)  # as PoseTask.predict_batch
        rotation, translation, size = pose_to_camera(out.rotation, out.translation, out.size, batch)
        return {
            "rotation": rotation,
            "translation": translation,
            "size": size,
            "keypoints": out.keypoints,
            "keypoint_nocs": out.keypoint_nocs,
        }

    def predict(
        self,
        rgb: np.ndarray,
        depth: np.ndarray,
        K: Any,
        masks: Sequence[np.ndarray] | np.ndarray,
        categories: Sequence[str] | Mapping[int, str],
        *,
        depth_scale: float = 1000.0,
        scores: Sequence[float] | None = None,
        seed: int = 0,
        generators: Sequence[np.random.Generator] | None = None,
        batch_size: int = 64,
        name: str = "frame",
    ) -> list[dict[str, Any]]:
        """Predict the pose and size of every masked object of one RGB-D frame.

        Args:
            rgb: ``(H, W, 3)`` uint8 RGB image.
            depth: ``(H, W)`` depth: integers in units of ``1/depth_scale`` m (uint16 mm by
                default) or floats in metres.
            K: ``(3, 3)`` camera matrix (or ``fx, fy, cx, cy``).
            masks: One ``(H, W)`` boolean mask per object, or one ``(H, W)`` integer
                instance map.
            categories: One class name per mask, or for an instance map ``{id: name}`` (a list
                names ids 1, 2, ...).
            depth_scale: Depth units per metre of integer depth.
            scores: Detection scores to pass through (default 1.0).
            seed: Seed of the point choice (object ``k`` uses ``default_rng([seed, k])``).
            generators: One generator per object instead of ``seed``.
            batch_size: Objects per forward pass.
            name: What the frame is called in error messages.

        Returns:
            One dict per object, in mask order: ``category`` (str), ``R`` ``(3, 3)``
            object→camera rotation, ``t`` ``(3,)`` object centre in metres, ``size`` ``(3,)``
            metric box extents, ``score`` (float), ``instance`` (the mask id).

        Raises:
            UserError: Bad input (sizes, empty masks, no depth, unknown class), naming ``name``.
        """
        if self.network.image_encoder.input_key != "rgb":
            raise UserError(
                f"this model's image encoder ({type(self.network.image_encoder).__name__}) "
                f"reads {self.network.image_encoder.input_key!r} maps, which only its dataset "
                "provides; a model for your own RGB-D frames needs an RGB encoder (e.g. DINOv2)."
            )
        samples, names, ids = self.samples(
            rgb, depth, K, masks, categories, depth_scale, seed, generators, name
        )
        outputs = []
        for start in range(0, len(samples), batch_size):
            outputs.append(self.forward_samples(samples[start : start + batch_size]))
        rotation = torch.cat([o["rotation"] for o in outputs]).double().cpu().numpy()
        translation = torch.cat([o["translation"] for o in outputs]).double().cpu().numpy()
        size = torch.cat([o["size"] for o in outputs]).double().cpu().numpy()
        return [
            {
                "category": names[k],
                "R": rotation[k],
                "t": translation[k],
                "size": size[k],
                "score": 1.0 if scores is None else float(scores[k]),
                "instance": int(ids[k]),
            }
            for k in range(len(samples))
        ]


def _dinov2_path(spec: Any, entry: dict[str, Any], override: str | Path | None, model: Path) -> Any:
    """The encoder spec pointing at a local weights file whose sha256 matches the export."""
    from gce.delivery.export import sha256_file
    from gce.models.encoders.dinov2 import resolve_weights_path
    from gce.registry import get_registry

    variant = get_registry().get(spec.group, spec.name).variant
    wanted = entry.get("weights_file")
    needs = (
        f"{model}: the model needs the DINOv2 weights file {wanted} (sha256 "
        f"{entry.get('weights_sha256')}), which is not embedded. Pass "
        "dinov2_weights=/path/to/file (CLI: --dinov2-weights) or set GCE_DINOV2_WEIGHTS."
    )
    try:
        path = resolve_weights_path(str(override) if override else spec.config.weights, variant)
    except UserError as error:
        raise UserError(f"{needs} ({error})") from None
    if path is None:
        raise UserError(needs)
    digest = sha256_file(path)
    if digest != entry.get("weights_sha256"):
        raise UserError(
            f"{model}: {path} has sha256 {digest}, but the model was trained with {wanted} of "
            f"sha256 {entry.get('weights_sha256')}; point dinov2_weights at that file."
        )
    return dataclasses.replace(spec, config=dataclasses.replace(spec.config, weights=str(path)))


def load_model(
    path: str | Path,
    device: str | torch.device | None = None,
    dinov2_weights: str | Path | None = None,
) -> PoseModel:
    """Load a model file written by ``gce export`` or ``gce import-agpose``.

    Args:
        path: The model file.
        device: Where to put the network (default: CPU).
        dinov2_weights: The DINOv2 weights file, when the model references one and the
            recipe's path / ``$GCE_DINOV2_WEIGHTS`` do not point at it.

    Returns:
        The model, in eval mode.

    Raises:
        UserError: Not a model file, an unknown format version, a missing or different DINOv2
            file, or plugins the model needs are not installed.
    """
    import yaml

    from gce.config.recipe import validate
    from gce.config.recipe_schema import PoseConfig
    from gce.delivery.export import ENCODER_PREFIX, EXTRA_STATE_PROVIDERS, read_export
    from gce.pipeline.stages.pose import build_network

    path = Path(path)
    content = read_export(path)
    data = yaml.safe_load(content["recipe"])
    data.pop("data", None)  # the sample options are stored: no dataset plugin needed to predict
    recipe, registry = validate(data, {}, f"{path} (recipe)")
    pose = recipe.pose if recipe.pose is not None else PoseConfig()
    encoder = content["image_encoder"]
    if not encoder["embedded"]:
        pose = dataclasses.replace(
            pose, image_encoder=_dinov2_path(pose.image_encoder, encoder, dinov2_weights, path)
        )
    categories = list(content["categories"])
    if encoder["embedded"]:  # the weights are in the file: no DINOv2 file is to be read
        from gce.delivery.agpose_import import _without_env

        with _without_env("GCE_DINOV2_WEIGHTS"):
            network = build_network(pose, len(categories), registry)
    else:
        network = build_network(pose, len(categories), registry)
    missing, unexpected = network.load_state_dict(content["network"], strict=False)
    if not encoder["embedded"]:
        missing = [k for k in missing if not k.startswith(ENCODER_PREFIX)]
    if missing or unexpected:
        raise UserError(
            f"{path}: the stored weights do not fit the network its recipe builds (missing "
            f"{missing[:5]}, unexpected {unexpected[:5]}); a plugin's version may differ from "
            f"the one it was exported with: {content['plugin_versions']}."
        )
    extras = content.get("extra_state") or {}
    for name, state in extras.items():
        if name not in EXTRA_STATE_PROVIDERS:
            raise UserError(
                f"{path}: holds extra state {name!r} that this gce installation cannot restore "
                f"(known: {sorted(EXTRA_STATE_PROVIDERS)})."
            )
        EXTRA_STATE_PROVIDERS[name].restore(network, state, path)
    if getattr(network.prior, "points", None) is not None and "shape_bank" not in extras:
        raise UserError(
            f"{path}: the model's prior reads the shape stages but the file holds no shape "
            "bank; re-export it with a gce that exports the shape stages."
        )
    from gce.data.sample import SampleConfig

    sample: dict[str, Any] = {
        k: tuple(v) if isinstance(v, list) else v for k, v in content["sample"].items()
    }
    sample_config = dataclasses.replace(
        SampleConfig(**sample), model_points=0, point_jitter=False, extra_channels=()
    )
    network.eval()
    if device is not None:
        network.to(device)
    info = {k: v for k, v in content.items() if k not in ("network", "extra_state")}
    return PoseModel(network, categories, sample_config, info)
