"""Semantic prototypes c_sem: render, encode, lift, kNN-aggregate, average (paper §3.2).

Paper §3.2 "Semantic Prototype Construction" (eq. 9) and appendix,
docs/reference-behaviour.md#semantic-prototypes. For every
training CAD model j of category k:

1. the mesh, normalised to unit box diagonal (the stage-1 NOCS frame), is ray-cast from the
   8 cube-corner cameras ``C_m = ρ·σ_m/√3`` (:func:`gce.render.raycast.cube_corner_cameras`),
   untextured under a point light (the paper: "each object instance without texture");
2. the frozen image encoder embeds each render (token type: ``key`` for the paper's
   prototype, ``value`` for its ablation, Table 3);
3. each hit pixel's feature -- the token map bilinearly upsampled to pixel resolution
   (``align_corners=False``, :func:`gce.models.image_features.sample_upsampled`) -- is lifted
   to the pixel ray's exact hit point (no depth back-projection error,
   docs/reference-behaviour.md#rendering);
4. every point i of the instance's stage-1 reconstruction ``U_j = s̄_j ⊙ (c + Σ ā_d v_d)``
   gets the mean of its k = 200 nearest lifted features (eq. 9; scipy ``cKDTree``);
5. ``c_sem^k[i]`` is the uniform mean of ``S_j[i]`` over the category's instances.

Row i of c_sem is tied to prototype point i (docs/reference-behaviour.md#prototype-correspondence):
the linear model never permutes
points, so stage 2's reconstruction inherits c_sem row by row.

On-disk format (a directory), version :data:`FORMAT_VERSION` = 1:

- ``c_sem.safetensors``: ``c_sem`` float32 (K, I, C), category k at index k (zeros for a
  category without training instances); ``trained`` bool (K,); ``points`` float32 (K, I, 3),
  the stage-1 prototypes c^k the rows belong to (stage-1 frame; zeros where not trained);
  ``instance_counts`` int64 (K,).
- ``prototypes.json``: ``{"format": "gce.prototypes", "version": 1, "encoder": name,
  "encoder_config": {...}, "token_type", "pretrained": bool, "weights": path | null,
  "feature_dim": C, "num_points": I, "category_names": [...], "instance_counts": {name: n},
  "trained_categories": [names], "frame": stage-1 frame, "stage1_hash", "settings": {...},
  "coverage": {name: {...}}, "seconds_per_instance"}``.
- ``viz/<category>.ply`` and ``viz/<category>.png``: PCA of c_sem as RGB on the prototype
  points (the paper's Fig. 5B).
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
import trimesh
from safetensors.torch import load_file, save_file
from scipy.spatial import cKDTree
from torch import Tensor

from gce.config.stage_configs import PrototypesConfig
from gce.data.sample import IMAGENET_MEAN, IMAGENET_STD
from gce.errors import DataError, PluginError, UserError
from gce.models.image_features import sample_upsampled
from gce.render.raycast import Lighting, RayCaster, RenderObject, RenderResult, cube_corner_cameras
from gce.ssr.artifact_files import read_header

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "InstanceMesh",
    "SemanticPrototypes",
    "aggregate_knn",
    "build_prototypes",
    "encoder_inputs",
    "hashed_settings",
    "instance_features",
    "lift_features",
    "load_instance_mesh",
    "load_prototypes",
    "no_meshes_error",
    "pca_colors",
    "reader_has_meshes",
    "render_views",
    "save_prototypes",
    "write_visualisations",
]

FORMAT_NAME = "gce.prototypes"
FORMAT_VERSION = 1
C_SEM_FILE = "c_sem.safetensors"
HEADER_FILE = "prototypes.json"
VIZ_DIR = "viz"

_KNN_CHUNK = 128  # queries per feature gather: 128 x 200 x 384 float32 is ~40 MB


# ----------------------------------------------------------------------------- meshes


@dataclasses.dataclass
class InstanceMesh:
    """One training CAD model, ready to render.

    Attributes:
        model_id: Dataset instance name.
        category: 0-based category id.
        mesh: The mesh in the normalised frame: stored frame divided by the box diagonal
            (unit diagonal, centred on the box, the stage-1 NOCS frame).
        frame_scale: Stage-1 frame = normalised frame × this (1 for ``nocs``, the diagonal in
            metres for ``metric``).
        part_ids: ``(F,)`` int global part id per face (SynthCat ``.parts.npy``; 0 = none), or
            ``None`` when the dataset has no part labels.
        face_colors: ``(F, 3)`` uint8 albedo per face from the mesh's own colours, or ``None``.
    """

    model_id: str
    category: int
    mesh: trimesh.Trimesh
    frame_scale: float = 1.0
    part_ids: np.ndarray | None = None
    face_colors: np.ndarray | None = None


def reader_has_meshes(reader: Any) -> bool:
    """Whether a dataset reader gives CAD meshes (``model_mesh`` or ``model_path``).

    A reader whose meshes are an optional download (NOCS) says so with ``has_meshes()``.
    """
    has_meshes = getattr(reader, "has_meshes", None)
    if callable(has_meshes):
        return bool(has_meshes())
    return callable(getattr(reader, "model_mesh", None)) or callable(
        getattr(reader, "model_path", None)
    )


def no_meshes_error(reader: Any) -> DataError:
    """The error for a reader without meshes (e.g. NOCS with the model pickles only)."""
    name = getattr(reader, "format", type(reader).__name__)
    where = f" at {reader.root}" if getattr(reader, "root", None) is not None else ""
    return DataError(
        f"the {name} dataset{where} gives no CAD meshes, and semantic prototypes render "
        "meshes (paper §3.2). For NOCS unpack the obj_models download (the mesh folders "
        "real_train/, train/, ...) under the dataset root (docs/datasets.md); otherwise use a "
        "HouseCat6D or SynthCat dataset for the prototypes stage, or drop 'prototypes' (and "
        "the semantic prior) from the recipe's stages."
    )


def load_instance_mesh(reader: Any, model_id: str, category: int, frame: str) -> InstanceMesh:
    """Read a training CAD model through a dataset reader and normalise it like stage 1.

    Stage 1's ``nocs`` clouds are the stored-frame surface samples divided by the norm of
    :meth:`~gce.data.reader.DatasetReader.model_size`; the mesh gets the same division, so the
    lifted points and the stage-1 reconstruction live in one frame
    (docs/reference-behaviour.md#stage-1-data).

    The mesh comes from ``reader.model_mesh(model_id)`` (a :class:`trimesh.Trimesh` in the
    frame of the reader's model clouds) when the reader has that method, else from the file
    ``reader.model_path(model_id)`` (HouseCat6D, SynthCat), whose sibling ``<stem>.parts.npy``
    (SynthCat) gives the local part id of every face.

    Args:
        reader: A dataset reader with meshes.
        model_id: The model.
        category: Its category id.
        frame: The stage-1 artifact's frame, ``nocs`` or ``metric``.

    Raises:
        DataError: The reader has no meshes (NOCS without its mesh download), or the mesh or
            its part file is unreadable.
    """
    from gce.data.models import load_mesh

    if not reader_has_meshes(reader):
        raise no_meshes_error(reader)
    path: Path | None = None
    if callable(getattr(reader, "model_mesh", None)):
        mesh = reader.model_mesh(model_id)
    else:
        path = Path(reader.model_path(model_id))
        mesh = load_mesh(path)
    diagonal = float(np.linalg.norm(reader.model_size(model_id)))
    if not np.isfinite(diagonal) or diagonal <= 0:
        raise DataError(
            f"model {model_id!r}: the box diagonal is {diagonal}; the mesh is degenerate."
        )
    colors = None
    if mesh.visual is not None and mesh.visual.kind is not None:
        colors = np.asarray(mesh.visual.to_color().face_colors)[:, :3].astype(np.uint8)
    normalised = trimesh.Trimesh(np.asarray(mesh.vertices) / diagonal, mesh.faces, process=False)
    part_ids = None
    part_file = None if path is None else path.with_suffix(".parts.npy")
    if part_file is not None and part_file.is_file():
        try:
            local = np.load(part_file, allow_pickle=False)
        except (OSError, ValueError) as error:
            raise DataError(f"{part_file}: cannot read the part ids ({error}).") from error
        if local.shape != (len(mesh.faces),):
            raise DataError(
                f"{part_file}: {local.shape} part ids for {len(mesh.faces)} faces of {path}."
            )
        from gce.data.synthcat.shapes import global_part_id

        name = reader.categories[category]
        part_ids = np.asarray(global_part_id(name, local.astype(np.int32)), dtype=np.int32)
    return InstanceMesh(
        model_id=model_id,
        category=category,
        mesh=normalised,
        frame_scale=1.0 if frame == "nocs" else diagonal,
        part_ids=part_ids,
        face_colors=colors,
    )


def _part_palette(part_ids: np.ndarray) -> np.ndarray:
    """A fixed, well-spread colour per part id (golden-ratio hues), uint8 (F, 3)."""
    import colorsys

    table = {
        int(p): colorsys.hsv_to_rgb((0.618033988749895 * int(p)) % 1.0, 0.65, 0.9)
        for p in np.unique(part_ids)
    }
    return (np.array([table[int(p)] for p in part_ids]) * 255).astype(np.uint8)


# ----------------------------------------------------------------------------- rendering


def hashed_settings(settings: PrototypesConfig) -> dict[str, Any]:
    """The render / aggregation settings that change c_sem (encoder and token type aside)."""
    return {
        f.name: getattr(settings, f.name)
        for f in dataclasses.fields(settings)
        if f.name not in (*PrototypesConfig.UNHASHED, "image_encoder", "token_type")
    }


def _check_settings(settings: PrototypesConfig) -> None:
    problems = []
    if settings.image_size < 1:
        problems.append(f"image_size must be positive, got {settings.image_size}")
    if not 0 < settings.fov_degrees < 180:
        problems.append(f"fov_degrees must lie in (0, 180), got {settings.fov_degrees}")
    if settings.camera_distance <= 0.5:
        problems.append(
            f"camera_distance must exceed 0.5 (the normalised object's radius bound), got "
            f"{settings.camera_distance}"
        )
    if settings.light_position is not None and len(settings.light_position) != 3:
        problems.append(f"light_position needs 3 values, got {list(settings.light_position)}")
    if len(settings.background) != 3:
        problems.append(f"background needs 3 values (RGB), got {list(settings.background)}")
    if settings.knn < 1:
        problems.append(f"knn must be at least 1, got {settings.knn}")
    if settings.views_per_batch < 1:
        problems.append(f"views_per_batch must be at least 1, got {settings.views_per_batch}")
    if problems:
        raise UserError("prototypes: " + "; ".join(problems) + ". Fix the recipe's section.")


def render_views(instance: InstanceMesh, settings: PrototypesConfig) -> list[RenderResult]:
    """Ray-cast the 8 cube-corner views of a normalised instance (RGB, depth, parts, hits).

    Args:
        instance: The mesh in the normalised frame.
        settings: Image size, field of view, camera distance, light, albedo, background.

    Raises:
        DataError: ``albedo`` asks for part colours or a texture the mesh lacks.
    """
    _check_settings(settings)
    face_colors = None
    if settings.albedo == "parts":
        if instance.part_ids is None:
            raise DataError(
                f"prototypes.albedo 'parts': model {instance.model_id!r} has no part ids "
                "(<model>.parts.npy, SynthCat only). Use albedo 'untextured' (the paper)."
            )
        face_colors = _part_palette(instance.part_ids)
    elif settings.albedo == "texture":
        if instance.face_colors is None:
            raise DataError(
                f"prototypes.albedo 'texture': model {instance.model_id!r} carries no colours. "
                "Use albedo 'untextured' (the paper) or 'parts'."
            )
        face_colors = instance.face_colors
    caster = RayCaster(
        [RenderObject(instance.mesh, face_colors=face_colors, part_ids=instance.part_ids)],
        background=cast(tuple[int, int, int], tuple(int(c) for c in settings.background)),
    )
    side = settings.image_size
    lighting = Lighting(
        position=None
        if settings.light_position is None
        else cast(tuple[float, float, float], tuple(settings.light_position)),
        ambient=settings.ambient,
        diffuse=settings.diffuse,
        specular=settings.specular,
    )
    cameras = cube_corner_cameras(settings.camera_distance, side, side, settings.fov_degrees)
    untextured = settings.albedo == "untextured"
    return [caster.render(camera, lighting, untextured=untextured) for camera in cameras]


# ----------------------------------------------------------------------------- features


def encoder_inputs(views: Sequence[RenderResult], encoder: Any) -> Tensor:
    """Stack the renders into the encoder's input ``(V, in_channels, H, W)``.

    ``input_key == "rgb"``: ImageNet-normalised colour (as the observation branch gets it,
    :mod:`gce.data.sample`). ``"parts"`` (the ``synthcat_parts`` oracle): the rendered part-id
    map, 0 where no ray hit or the face has no part.

    Raises:
        PluginError: The encoder reads another input.
        DataError: A part-reading encoder on a mesh without part ids.
    """
    key = getattr(encoder, "input_key", "rgb")
    if key == "rgb":
        rgb = torch.from_numpy(np.stack([v.rgb for v in views])).to(torch.float32) / 255.0
        mean = torch.from_numpy(IMAGENET_MEAN).view(1, 1, 1, 3)
        std = torch.from_numpy(IMAGENET_STD).view(1, 1, 1, 3)
        return ((rgb - mean) / std).permute(0, 3, 1, 2).contiguous()
    if key == "parts":
        parts = np.stack([v.part for v in views])
        if not (parts >= 0).any():
            raise DataError(
                f"image encoder {type(encoder).__name__} reads part-id maps, but the rendered "
                "mesh has no part ids (<model>.parts.npy, SynthCat only). Use an RGB encoder."
            )
        return torch.from_numpy(np.clip(parts, 0, None)).to(torch.float32).unsqueeze(1)
    raise PluginError(
        f"image encoder {type(encoder).__name__} reads batch key {key!r}; the prototypes stage "
        "can render 'rgb' and 'parts' only."
    )


@torch.no_grad()
def lift_features(
    views: Sequence[RenderResult],
    encoder: Any,
    token_type: str,
    device: str | torch.device = "cpu",
    views_per_batch: int = 8,
) -> tuple[np.ndarray, Tensor]:
    """Encode the renders and lift each hit pixel's feature to its exact 3-D hit point.

    Args:
        views: Renders (their world frame is the normalised object frame).
        encoder: A frozen :class:`~gce.models.interfaces.ImageEncoder` (already on ``device``).
        token_type: Token type passed to ``encoder.forward``.
        device: Where the encoder runs.
        views_per_batch: Renders per encoder call.

    Returns:
        ``points (M, 3)`` float64 hit points and ``features (M, C)`` float32 CPU tensor, the
        token map bilinearly upsampled (``align_corners=False``) at each hit pixel.

    Raises:
        UserError: The image size is not a multiple of the encoder's patch size.
    """
    H, W = views[0].depth.shape
    patch = int(encoder.patch_size)
    if H % patch or W % patch:
        raise UserError(
            f"prototypes.image_size {H} is not a multiple of the image encoder's patch size "
            f"{patch}; use e.g. {max(patch, H // patch * patch)}."
        )
    points, features = [], []
    for start in range(0, len(views), views_per_batch):
        chunk = views[start : start + views_per_batch]
        images = encoder_inputs(chunk, encoder).to(device)
        maps = encoder(images, token_type).float()
        for view, feature_map in zip(chunk, maps, strict=True):
            if len(view.pixel_index) == 0:
                continue
            choose = torch.as_tensor(view.pixel_index, dtype=torch.int64, device=device)
            lifted = sample_upsampled(feature_map.unsqueeze(0), choose.unsqueeze(0), (H, W))[0]
            points.append(view.hit_points_world)
            features.append(lifted.cpu())
    if not points:
        raise DataError(
            "no camera ray hit the object: check prototypes.camera_distance and fov_degrees."
        )
    return np.concatenate(points), torch.cat(features)


def aggregate_knn(
    points: np.ndarray, features: Tensor, queries: np.ndarray, k: int
) -> tuple[Tensor, np.ndarray]:
    """Mean of the ``k`` lifted features nearest to every query point (paper eq. 9).

    Args:
        points: ``(M, 3)`` lifted points P_j.
        features: ``(M, C)`` their features F_j.
        queries: ``(I, 3)`` reconstruction points U_j, same frame.
        k: Neighbours per query (paper: 200).

    Returns:
        ``S_j (I, C)`` float32 and the neighbour distances ``(I, k)`` (ascending).

    Raises:
        DataError: Fewer than ``k`` lifted points.
    """
    if len(points) < k:
        raise DataError(
            f"only {len(points)} lifted points for knn = {k}: raise prototypes.image_size or "
            "lower prototypes.knn."
        )
    tree = cKDTree(np.asarray(points, dtype=np.float64))
    distances, index = tree.query(np.asarray(queries, dtype=np.float64), k=k, workers=-1)
    distances = np.asarray(distances).reshape(len(queries), k)
    index = torch.from_numpy(np.asarray(index, dtype=np.int64).reshape(len(queries), k))
    out = torch.empty(len(queries), features.shape[1], dtype=torch.float32)
    for start in range(0, len(queries), _KNN_CHUNK):
        rows = index[start : start + _KNN_CHUNK]
        out[start : start + _KNN_CHUNK] = features[rows].to(torch.float32).mean(dim=1)
    return out, distances


def instance_features(
    instance: InstanceMesh,
    reconstruction: np.ndarray,
    encoder: Any,
    token_type: str,
    settings: PrototypesConfig,
) -> tuple[Tensor, dict[str, float]]:
    """``S_j (I, C)``: the instance's lifted features aggregated onto its reconstruction.

    Args:
        instance: The normalised mesh.
        reconstruction: ``(I, 3)`` stage-1 reconstruction U_j in the stage-1 frame.
        encoder: The frozen image encoder (on ``settings.device``).
        token_type: Token type of the prototype.
        settings: The stage section.

    Returns:
        ``S_j`` and coverage statistics in normalised units: ``nearest_mean`` /
        ``nearest_max`` (distance of each reconstruction point to its nearest lifted point),
        ``knn_radius_mean`` (distance to the k-th neighbour), ``lifted_points``.
    """
    views = render_views(instance, settings)
    points, features = lift_features(
        views, encoder, token_type, settings.device, settings.views_per_batch
    )
    queries = np.asarray(reconstruction, dtype=np.float64) / instance.frame_scale
    aggregated, distances = aggregate_knn(points, features, queries, settings.knn)
    stats = {
        "nearest_mean": float(distances[:, 0].mean()),
        "nearest_max": float(distances[:, 0].max()),
        "knn_radius_mean": float(distances[:, -1].mean()),
        "lifted_points": float(len(points)),
    }
    return aggregated, stats


# ----------------------------------------------------------------------------- prototypes


@dataclasses.dataclass
class SemanticPrototypes:
    """The semantic prototypes of every category, tied row by row to the stage-1 prototypes.

    Attributes:
        category_names: K names; category id k is index k.
        c_sem: ``(K, I, C)`` float32; row i of category k describes prototype point i.
        trained: ``(K,)`` bool: categories with at least one training instance (the others
            are zeros and must not be used).
        points: ``(K, I, 3)`` float32 stage-1 prototypes c^k (stage-1 frame) the rows belong to
            (zeros for untrained categories).
        instance_counts: Training instances averaged per category.
        encoder: Registered name of the image encoder.
        encoder_config: Its recipe node parameters.
        token_type: Token type the features are (``key``, ``value``, ...).
        pretrained: Whether the encoder had pretrained weights.
        weights: The weights file, when the encoder reads one.
        frame: The stage-1 frame (``nocs`` or ``metric``).
        stage1_hash: Hash of the stage-1 artifact the reconstructions came from.
        settings: The render / aggregation settings (the stage section, hashed part).
        coverage: Per category name, the worst-instance coverage statistics.
        seconds_per_instance: Mean wall time per instance (render + encode + kNN).
    """

    category_names: list[str]
    c_sem: Tensor
    trained: Tensor
    points: Tensor
    instance_counts: list[int]
    encoder: str
    token_type: str
    pretrained: bool
    encoder_config: dict[str, Any] = dataclasses.field(default_factory=dict)
    weights: str | None = None
    frame: str = "nocs"
    stage1_hash: str | None = None
    settings: dict[str, Any] = dataclasses.field(default_factory=dict)
    coverage: dict[str, dict[str, float]] = dataclasses.field(default_factory=dict)
    seconds_per_instance: float | None = None

    @property
    def num_points(self) -> int:
        """I."""
        return int(self.c_sem.shape[1])

    @property
    def feature_dim(self) -> int:
        """C."""
        return int(self.c_sem.shape[2])

    def trained_categories(self) -> list[int]:
        """Category ids that have a prototype."""
        return [int(k) for k in torch.nonzero(self.trained).flatten()]

    def check_category(self, category: int) -> None:
        """Raise :class:`~gce.errors.DataError` unless ``category`` has a prototype."""
        if not (0 <= category < len(self.category_names) and bool(self.trained[category])):
            name = (
                self.category_names[category]
                if 0 <= category < len(self.category_names)
                else category
            )
            raise DataError(
                f"category {name!r} has no semantic prototype: no training instance of it "
                "reached the prototypes stage. Add its CAD models to the training split."
            )

    def semantic(self, category: Tensor) -> Tensor:
        """``c_sem`` of each sample's category: ``category (B,)`` int64 -> ``(B, I, C)``.

        Raises:
            DataError: A category without a prototype.
        """
        for k in torch.unique(category).tolist():
            self.check_category(int(k))
        return self.c_sem.to(category.device)[category]


def build_prototypes(
    stage1: Any,
    load_mesh: Callable[[str, int], InstanceMesh],
    encoder: Any,
    token_type: str,
    settings: PrototypesConfig,
    encoder_name: str = "",
    encoder_config: dict[str, Any] | None = None,
    weights: str | None = None,
    stage1_hash: str | None = None,
    log: Callable[[str], None] | None = None,
) -> SemanticPrototypes:
    """Compute c_sem for every category of a stage-1 artifact.

    See docs/reference-behaviour.md#semantic-prototypes.

    Args:
        stage1: A :class:`~gce.ssr.stage1_artifact.Stage1Artifact`; its code table lists the
            training instances and its reconstructions are the kNN queries.
        load_mesh: ``(model_id, category) -> InstanceMesh`` (e.g. :func:`load_instance_mesh`
            bound to a reader).
        encoder: The frozen image encoder (moved to ``settings.device`` here, eval mode).
        token_type: Token type to build the prototype from.
        settings: The stage section.
        encoder_name: Registered name, recorded in the artifact.
        encoder_config: Recipe node parameters, recorded.
        weights: Weights file, recorded.
        stage1_hash: Stage-1 artifact hash, recorded.
        log: One-line progress printer.

    Raises:
        UserError: Bad settings or an unknown token type.
        DataError: A mesh cannot be read or gives too few lifted points.
    """
    _check_settings(settings)
    known = tuple(getattr(encoder, "token_types", ()))
    if known and token_type not in known:
        raise UserError(
            f"image encoder {encoder_name or type(encoder).__name__} has no token type "
            f"{token_type!r}; it exposes {', '.join(known)}. Set prototypes.token_type."
        )
    encoder = encoder.to(settings.device).eval()
    names = list(stage1.category_names)
    K, points_per_shape = len(names), stage1.num_points
    reconstructions = stage1.reconstruct_instances().detach().cpu().numpy()
    sums: dict[int, Tensor] = {}
    counts = [0] * K
    coverage: dict[str, dict[str, float]] = {}
    started = time.perf_counter()
    for row, item in enumerate(stage1.instances):
        instance = load_mesh(item.model_id, item.category)
        features, stats = instance_features(
            instance, reconstructions[row], encoder, token_type, settings
        )
        if settings.normalise == "before":
            features = torch.nn.functional.normalize(features, dim=-1)
        sums[item.category] = sums.get(item.category, 0) + features
        counts[item.category] += 1
        worst = coverage.setdefault(names[item.category], {})
        for key, value in stats.items():  # the worst instance: farthest, fewest points
            pick = min if key == "lifted_points" else max
            worst[key] = pick(worst.get(key, value), value)
        if log is not None:
            log(
                f"[prototypes] {row + 1}/{len(stage1.instances)} {item.model_id}: "
                f"{int(stats['lifted_points'])} lifted points, nearest ≤ "
                f"{stats['nearest_max']:.4f}"
            )
    elapsed = time.perf_counter() - started
    if not sums:
        raise DataError("the stage-1 artifact lists no training instance; rerun stage 1.")
    C = next(iter(sums.values())).shape[1]
    c_sem = torch.zeros(K, points_per_shape, C, dtype=torch.float32)
    for k, total in sums.items():
        c_sem[k] = total / counts[k]
        if settings.normalise == "after":
            c_sem[k] = torch.nn.functional.normalize(c_sem[k], dim=-1)
    trained = torch.tensor([n > 0 for n in counts], dtype=torch.bool)
    points = stage1.prototypes.detach().to("cpu", torch.float32).clone()
    points[~trained] = 0.0  # stage 1 leaves untrained categories undefined (NaN)
    return SemanticPrototypes(
        category_names=names,
        c_sem=c_sem,
        trained=trained,
        points=points,
        instance_counts=counts,
        encoder=encoder_name or type(encoder).__name__,
        token_type=token_type,
        pretrained=bool(getattr(encoder, "pretrained", False)),
        encoder_config=dict(encoder_config or {}),
        weights=weights,
        frame=str(stage1.frame),
        stage1_hash=stage1_hash,
        settings=json.loads(json.dumps(hashed_settings(settings))),
        coverage=coverage,
        seconds_per_instance=elapsed / len(stage1.instances),
    )


# ----------------------------------------------------------------------------- storage


def save_prototypes(directory: Path | str, prototypes: SemanticPrototypes) -> Path:
    """Write ``prototypes`` into ``directory`` (created); returns the directory."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tensors = {
        "c_sem": prototypes.c_sem.detach().to("cpu", torch.float32).contiguous(),
        "trained": prototypes.trained.detach().to("cpu", torch.bool).contiguous(),
        "points": prototypes.points.detach().to("cpu", torch.float32).contiguous(),
        "instance_counts": torch.tensor(prototypes.instance_counts, dtype=torch.int64),
    }
    save_file(tensors, str(directory / C_SEM_FILE))
    names = prototypes.category_names
    header = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "encoder": prototypes.encoder,
        "encoder_config": prototypes.encoder_config,
        "token_type": prototypes.token_type,
        "pretrained": prototypes.pretrained,
        "weights": prototypes.weights,
        "feature_dim": prototypes.feature_dim,
        "num_points": prototypes.num_points,
        "category_names": names,
        "instance_counts": {n: c for n, c in zip(names, prototypes.instance_counts, strict=True)},
        "trained_categories": [names[k] for k in prototypes.trained_categories()],
        "frame": prototypes.frame,
        "stage1_hash": prototypes.stage1_hash,
        "settings": prototypes.settings,
        "coverage": prototypes.coverage,
        "seconds_per_instance": prototypes.seconds_per_instance,
    }
    (directory / HEADER_FILE).write_text(json.dumps(header, indent=1) + "\n")
    return directory


def load_prototypes(directory: Path | str) -> SemanticPrototypes:
    """Read a prototypes artifact written by :func:`save_prototypes` (no Lightning needed).

    Raises:
        UserError: The directory holds another format or an unknown version.
        DataError: A file is missing or malformed, or the shapes disagree.
    """
    directory = Path(directory)
    header_path, tensor_path = directory / HEADER_FILE, directory / C_SEM_FILE
    header = read_header(
        header_path,
        [tensor_path],
        FORMAT_NAME,
        FORMAT_VERSION,
        "semantic-prototypes artifact",
        "gce prototypes RECIPE --force",
    )
    tensors = load_file(str(tensor_path))
    try:
        names = list(header["category_names"])
        prototypes = SemanticPrototypes(
            category_names=names,
            c_sem=tensors["c_sem"],
            trained=tensors["trained"].to(torch.bool),
            points=tensors["points"],
            instance_counts=[int(c) for c in tensors["instance_counts"]],
            encoder=str(header["encoder"]),
            token_type=str(header["token_type"]),
            pretrained=bool(header["pretrained"]),
            encoder_config=dict(header.get("encoder_config") or {}),
            weights=header.get("weights"),
            frame=str(header["frame"]),
            stage1_hash=header.get("stage1_hash"),
            settings=dict(header.get("settings") or {}),
            coverage=dict(header.get("coverage") or {}),
            seconds_per_instance=header.get("seconds_per_instance"),
        )
    except (KeyError, TypeError, ValueError) as error:
        raise DataError(f"{directory}: malformed prototypes artifact ({error!r}).") from error
    K, npts, C = len(names), int(header["num_points"]), int(header["feature_dim"])
    shapes = {
        "c_sem": (tuple(prototypes.c_sem.shape), (K, npts, C)),
        "trained": (tuple(prototypes.trained.shape), (K,)),
        "points": (tuple(prototypes.points.shape), (K, npts, 3)),
    }
    for key, (got, expected) in shapes.items():
        if got != expected:
            raise DataError(
                f"{tensor_path}: {key} has shape {got}, expected {expected} from {header_path}."
            )
    if len(prototypes.instance_counts) != K:
        raise DataError(f"{tensor_path}: instance_counts has {len(prototypes.instance_counts)}.")
    return prototypes


# ----------------------------------------------------------------------------- visualisation


def pca_colors(features: Tensor) -> np.ndarray:
    """RGB (I, 3) uint8 from the first three principal components of ``features (I, C)``.

    Each component is min-max scaled to [0, 255]; its sign is fixed so that its largest
    loading is positive (deterministic colours).
    """
    x = features.detach().to(torch.float64).cpu()
    x = x - x.mean(dim=0, keepdim=True)
    _, _, vh = torch.linalg.svd(x, full_matrices=False)
    comps = vh[:3]
    signs = torch.sign(comps.gather(1, comps.abs().argmax(dim=1, keepdim=True)))
    projected = x @ (comps * signs).T
    if projected.shape[1] < 3:
        projected = torch.cat(
            [projected, torch.zeros(len(x), 3 - projected.shape[1], dtype=x.dtype)], dim=1
        )
    low, high = projected.min(dim=0).values, projected.max(dim=0).values
    scaled = (projected - low) / torch.clamp(high - low, min=1e-12)
    return (scaled.numpy() * 255.0).round().astype(np.uint8)


def write_visualisations(prototypes: SemanticPrototypes, directory: Path | str) -> list[Path]:
    """Write ``<category>.ply`` (coloured points) and ``<category>.png`` per trained category.

    The PNG shows the prototype points coloured by PCA of c_sem from the front (x, y), the
    side (z, y) and the top (x, z), nearer points drawn last (paper Fig. 5B).

    Returns:
        The files written.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for k in prototypes.trained_categories():
        name = prototypes.category_names[k]
        points = prototypes.points[k].numpy()
        colors = pca_colors(prototypes.c_sem[k])
        cloud = trimesh.PointCloud(
            points,
            colors=np.concatenate([colors, np.full((len(colors), 1), 255, np.uint8)], axis=1),
        )
        ply = directory / f"{name}.ply"
        cloud.export(str(ply))
        figure = Figure(figsize=(9, 3.2), dpi=100)
        FigureCanvasAgg(figure)
        views = (("front (x, y)", 0, 1, 2), ("side (z, y)", 2, 1, 0), ("top (x, z)", 0, 2, 1))
        for column, (title, a, b, depth) in enumerate(views):
            axis = figure.add_subplot(1, 3, column + 1)
            order = np.argsort(points[:, depth])
            axis.scatter(points[order, a], points[order, b], c=colors[order] / 255.0, s=6)
            axis.set_aspect("equal")
            axis.set_title(title, fontsize=9)
            axis.set_xticks([])
            axis.set_yticks([])
        figure.suptitle(
            f"{name}: PCA of c_sem ({prototypes.encoder}, {prototypes.token_type} tokens)",
            fontsize=10,
        )
        png = directory / f"{name}.png"
        figure.savefig(png, bbox_inches="tight")
        written += [ply, png]
    return written
