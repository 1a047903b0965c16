"""SynthCat scenes: objects on a textured table, random cameras, sensor-like RGB-D.

A scene is static (like a HouseCat6D sequence): a few instances stand on a textured support plane
at random positions and headings; each frame is a random camera looking at the table. Frames are
ray cast with :mod:`gce.render.raycast`, then made sensor-like: RGB pixel noise; depth with
z-dependent Gaussian noise (the Kinect model of Nguyen et al. 2012, σ = 1.2 mm + 1.9 mm·(z-0.4)²),
missing depth at depth discontinuities, at grazing angles and in sparse speckles, then stored as
uint16 millimetres. Labels are computed from the object and camera poses in HouseCat6D's
conventions (docs/reference-behaviour.md#housecat6d-layout): per frame, every scene object in
instance-id order (ids
1..N, as ``meta.txt``), object→camera rotation, object-centre translation in metres, metric box
extents ``gt_scales``, the model name and the 2-D box [y1, x1, y2, x2] of its visible mask
(exclusive end, as NOCS' ``extract_bboxes``; the projected 3-D box when fully occluded) and,
beyond HouseCat6D's keys, its visible fraction ``visib_fract``. The partial-observation effects
(occluders, truncation, transparent depth, noise level) follow a
:class:`~gce.config.components.difficulty.Difficulty`.

World frame: the table top is the plane y = 0, +y up; objects stand upright (object +y = world
+y) with a random rotation about y.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import cast

import cv2
import numpy as np
import trimesh

from gce.config.components.difficulty import PRESETS, Difficulty
from gce.data.synthcat.shapes import CATEGORIES, SynthShape, class_id, global_part_id
from gce.render.raycast import Camera, Lighting, RayCaster, RenderObject, look_at


@dataclass
class PlacedObject:
    """One instance in a scene.

    Attributes:
        shape: The CAD instance.
        instance_id: 1-based id (the instance map value and ``meta.txt``'s first column).
        obj_to_world: (4, 4) pose on the table.
    """

    shape: SynthShape
    instance_id: int
    obj_to_world: np.ndarray


@dataclass
class SceneLayout:
    """A static scene: table, objects, light and background.

    Attributes:
        objects: The placed instances, in instance-id order.
        table_size: (x, z) extent of the table top in metres.
        table_colors: (2, 3) the two albedos of the table texture, in [0, 1].
        table_pattern: 0 = wood stripes, 1 = tiles.
        table_period: Pattern period in metres.
        light_position: (3,) point light in the world.
        background: RGB (0..255) where no surface is hit (depth is missing there).
    """

    objects: list[PlacedObject]
    table_size: tuple[float, float]
    table_colors: np.ndarray
    table_pattern: int
    table_period: float
    light_position: np.ndarray
    background: tuple[int, int, int]


@dataclass
class Frame:
    """One written frame.

    Attributes:
        rgb: (H, W, 3) uint8 RGB.
        depth_mm: (H, W) uint16 depth in millimetres, 0 = missing.
        instance: (H, W) uint8 instance id, 0 = background / table.
        parts: (H, W) uint8 global part id (:func:`~gce.data.synthcat.shapes.global_part_id`).
        label: The ``labels/XXXXXX_label.pkl`` dict.
        cam_to_world: (4, 4) camera pose.
    """

    rgb: np.ndarray
    depth_mm: np.ndarray
    instance: np.ndarray
    parts: np.ndarray
    label: dict
    cam_to_world: np.ndarray


def _footprint(shape: SynthShape) -> float:
    ext = shape.extents
    return 0.5 * float(np.hypot(ext[0], ext[2]))


def sample_layout(shapes: list[SynthShape], rng: np.random.Generator) -> SceneLayout:
    """Place ``shapes`` on a table without interpenetration, with a random table style and light.

    Args:
        shapes: Instances of the scene, in instance-id order.
        rng: The scene's generator.

    Returns:
        The layout.
    """
    radii = np.array([_footprint(s) for s in shapes])
    spread = 0.1 + 0.5 * np.sqrt(np.sum(radii**2))
    positions: list[np.ndarray] = []
    for radius in radii:
        for attempt in range(400):
            grow = 1.0 + attempt / 100.0
            p = rng.uniform(-spread * grow, spread * grow, size=2)
            if all(
                np.linalg.norm(p - q) > 0.9 * (radius + r) + 0.005
                for q, r in zip(positions, radii, strict=False)
            ):
                break
        positions.append(p)
    objects = []
    for k, (shape, p) in enumerate(zip(shapes, positions, strict=True)):
        pose = trimesh.transformations.rotation_matrix(rng.uniform(0, 2 * np.pi), [0, 1, 0])
        pose[:3, 3] = [p[0], shape.extents[1] / 2.0, p[1]]
        objects.append(PlacedObject(shape, k + 1, pose))
    hue = rng.uniform(0.0, 1.0)
    base = np.array(
        [0.55 + 0.3 * np.cos(2 * np.pi * hue), 0.5, 0.45 + 0.3 * np.sin(2 * np.pi * hue)]
    )
    base = np.clip(base * rng.uniform(0.6, 1.1), 0.05, 0.95)
    colors = np.stack([base, np.clip(base * rng.uniform(0.6, 0.85), 0, 1)])
    return SceneLayout(
        objects=objects,
        table_size=(float(rng.uniform(1.0, 1.6)), float(rng.uniform(0.8, 1.2))),
        table_colors=colors,
        table_pattern=int(rng.integers(2)),
        table_period=float(rng.uniform(0.02, 0.08)),
        light_position=np.array(
            [rng.uniform(-0.6, 0.6), rng.uniform(0.9, 1.6), rng.uniform(-0.6, 0.6)]
        ),
        background=cast(tuple[int, int, int], tuple(int(c) for c in rng.integers(60, 200, size=3))),
    )


def _table_texture(layout: SceneLayout):  # -> TextureFn
    colors, period, pattern = layout.table_colors, layout.table_period, layout.table_pattern

    def texture(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
        x, z = points[:, 0], points[:, 2]
        if pattern == 0:  # wood-like stripes with a slow wobble
            s = 0.5 + 0.5 * np.sin(2 * np.pi * (x + 0.01 * np.sin(z * 37.0)) / period)
        else:  # tiles with grout lines
            s = ((np.floor(x / period) + np.floor(z / period)) % 2).astype(np.float64)
        return colors[0] * (1 - s)[:, None] + colors[1] * s[:, None]

    return texture


def build_caster(layout: SceneLayout, extra: Sequence[RenderObject] = ()) -> RayCaster:
    """Ray caster over the table and the placed objects (table = instance 0, no parts).

    Args:
        layout: The scene.
        extra: More objects (a frame's occluders, instance 0).
    """
    sx, sz = layout.table_size
    table = trimesh.creation.box((sx, 0.03, sz))
    table.apply_translation((0, -0.015, 0))
    objects = [RenderObject(table, np.eye(4), texture=_table_texture(layout), instance_id=0)]
    for placed in layout.objects:
        objects.append(
            RenderObject(
                placed.shape.mesh,
                placed.obj_to_world,
                face_colors=placed.shape.face_colors,
                part_ids=global_part_id(
                    placed.shape.category, placed.shape.part_ids.astype(np.int32)
                ),
                instance_id=placed.instance_id,
            )
        )
    return RayCaster([*objects, *extra], background=layout.background)


def silhouette_casters(layout: SceneLayout) -> list[RayCaster]:
    """One ray caster per placed object, alone: its unoccluded render for ``visib_fract``."""
    return [
        RayCaster([RenderObject(o.shape.mesh, o.obj_to_world, instance_id=o.instance_id)])
        for o in layout.objects
    ]


def default_intrinsics(width: int, height: int) -> np.ndarray:
    """K of SynthCat: NOCS CAMERA's focal length (577.5 at 640 px) scaled to the width."""
    f = 577.5 * width / 640.0
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def _sample_pose(
    layout: SceneLayout, K: np.ndarray, height: int, rng: np.random.Generator
) -> np.ndarray:
    pos = np.array([o.obj_to_world[:3, 3] for o in layout.objects])
    radii = np.array([_footprint(o.shape) for o in layout.objects])
    centre = pos.mean(0)
    target = centre + np.array([rng.normal(0, 0.02), rng.uniform(0.0, 0.04), rng.normal(0, 0.02)])
    target[1] = max(target[1], 0.0)
    extent = float(np.max(np.linalg.norm(pos[:, [0, 2]] - centre[[0, 2]], axis=1) + radii))
    half_fov = np.arctan(height / 2.0 / K[1, 1])
    distance = max(rng.uniform(0.45, 0.85), extent / np.tan(half_fov) * rng.uniform(0.9, 1.2))
    elevation, azimuth = np.radians(rng.uniform(25, 65)), rng.uniform(0, 2 * np.pi)
    eye = target + distance * np.array(
        [
            np.cos(elevation) * np.cos(azimuth),
            np.sin(elevation),
            np.cos(elevation) * np.sin(azimuth),
        ]
    )
    pose = look_at(eye, target)
    roll = trimesh.transformations.rotation_matrix(np.radians(rng.normal(0, 3)), [0, 0, 1])
    return pose @ roll


def sample_camera(
    layout: SceneLayout,
    caster: RayCaster,
    K: np.ndarray,
    size: tuple[int, int],
    rng: np.random.Generator,
    tries: int = 8,
) -> np.ndarray:
    """A random camera looking at the table that sees every object (checked at 1/4 resolution).

    Up to ``tries`` poses are drawn; the first in which every object covers at least two
    coarse pixels wins, otherwise the one whose least visible object is largest.

    Returns:
        (4, 4) camera-to-world pose.
    """
    width, height = size
    scale = 4
    K_small = K.copy()
    K_small[:2] /= scale
    best: np.ndarray | None = None
    best_score = -1
    n = len(layout.objects)
    for _ in range(tries):
        pose = _sample_pose(layout, K, height, rng)
        small = caster.render(
            Camera(K_small, width // scale, height // scale, pose), untextured=True
        )
        counts = np.bincount(small.instance.ravel(), minlength=n + 1)[1:]
        score = int(counts.min())
        if score >= 2:
            return pose
        if score > best_score:
            best, best_score = pose, score
    if best is None:
        raise ValueError(f"no camera pose drawn: tries must be at least 1, got {tries}")
    return best


def add_depth_noise(
    depth: np.ndarray,
    cos_incidence: np.ndarray,
    rng: np.random.Generator,
    noise_scale: float = 1.0,
) -> np.ndarray:
    """Sensor-like depth: z-dependent noise, holes at discontinuities, grazing angles, speckles.

    Args:
        depth: (H, W) clean z-depth in metres, 0 = no surface.
        cos_incidence: (H, W) |cos| between ray and surface normal.
        rng: The frame's generator.
        noise_scale: Multiplier of the noise σ (1 = the Kinect model).

    Returns:
        (H, W) noisy depth in metres, 0 = missing.
    """
    valid = depth > 0
    sigma = (0.0012 + 0.0019 * (depth - 0.4) ** 2) * noise_scale
    noisy = np.where(valid, depth + rng.normal(size=depth.shape) * sigma, 0.0)
    padded = np.pad(depth, 1, mode="edge")
    jump = np.zeros_like(depth)
    for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
        nb = padded[dy : dy + depth.shape[0], dx : dx + depth.shape[1]]
        jump = np.maximum(jump, np.abs(nb - depth))
    edges = (jump > 0.01 + 0.02 * depth).astype(np.uint8)
    edges = cv2.dilate(edges, np.ones((3, 3), np.uint8)).astype(bool)
    drop = edges & (rng.random(depth.shape) < 0.6)
    drop |= cos_incidence < 0.12
    drop |= rng.random(depth.shape) < 0.002
    noisy[drop | ~valid] = 0.0
    return noisy


def _bbox(mask: np.ndarray) -> np.ndarray | None:
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    if len(rows) == 0:
        return None
    return np.array([rows[0], cols[0], rows[-1] + 1, cols[-1] + 1], dtype=np.int32)


def _projected_bbox(
    shape: SynthShape, obj_to_cam: np.ndarray, K: np.ndarray, size: tuple[int, int]
) -> np.ndarray:
    ext = shape.extents / 2
    corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T * ext
    cam = corners @ obj_to_cam[:3, :3].T + obj_to_cam[:3, 3]
    z = np.maximum(cam[:, 2], 1e-3)
    u = K[0, 0] * cam[:, 0] / z + K[0, 2]
    v = K[1, 1] * cam[:, 1] / z + K[1, 2]
    width, height = size
    x1, x2 = np.clip([u.min(), u.max() + 1], 0, width - 1).astype(int)
    y1, y2 = np.clip([v.min(), v.max() + 1], 0, height - 1).astype(int)
    return np.array([y1, x1, max(y2, y1 + 1), max(x2, x1 + 1)], dtype=np.int32)


# ----------------------------------------------------------------------------- difficulty


def _project(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    z = np.maximum(points_cam[:, 2], 1e-3)
    return np.stack(
        [K[0, 0] * points_cam[:, 0] / z + K[0, 2], K[1, 1] * points_cam[:, 1] / z + K[1, 2]], 1
    )


def _box_corners(shape: SynthShape) -> np.ndarray:
    ext = shape.extents / 2
    return np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T * ext


def _corners_in_camera(placed: PlacedObject, cam_to_world: np.ndarray) -> np.ndarray:
    obj_to_cam = np.linalg.inv(cam_to_world) @ placed.obj_to_world
    return _box_corners(placed.shape) @ obj_to_cam[:3, :3].T + obj_to_cam[:3, 3]


def truncate_view(
    layout: SceneLayout,
    cam_to_world: np.ndarray,
    K: np.ndarray,
    size: tuple[int, int],
    difficulty: Difficulty,
    rng: np.random.Generator,
) -> np.ndarray:
    """With probability ``difficulty.truncation``, pan the camera so one object crosses a border.

    A random object's projected box is pushed over the left or right image border by a
    fraction ``truncation_cut`` of its projected width, by rotating the camera about its own
    y axis. The pan is dropped when it would move another object's centre out of the image
    (every other object stays at least partly in view). Draws nothing when truncation is 0.

    Returns:
        (4, 4) camera-to-world pose (the input when no pan is applied).
    """
    if difficulty.truncation <= 0:
        return cam_to_world
    apply = rng.random() < difficulty.truncation
    target = int(rng.integers(len(layout.objects)))
    cut = rng.uniform(*difficulty.truncation_cut)
    right = rng.random() < 0.5
    if not apply:
        return cam_to_world
    width, height = size
    corners = _corners_in_camera(layout.objects[target], cam_to_world)
    if np.any(corners[:, 2] <= 1e-3):
        return cam_to_world
    u = _project(corners, K)[:, 0]
    span = float(u.max() - u.min())
    shift = (width - 1 + cut * span - u.max()) if right else (-cut * span - u.min())
    centre = np.linalg.inv(cam_to_world) @ layout.objects[target].obj_to_world[:, 3]
    alpha = np.arctan2(centre[0], centre[2])
    u_centre = K[0, 0] * centre[0] / centre[2] + K[0, 2]
    beta = alpha - np.arctan((u_centre + shift - K[0, 2]) / K[0, 0])
    panned = cam_to_world @ trimesh.transformations.rotation_matrix(beta, [0, 1, 0])
    world_to_cam = np.linalg.inv(panned)
    for k, placed in enumerate(layout.objects):
        if k == target:
            continue
        c = world_to_cam @ placed.obj_to_world[:, 3]
        if c[2] <= 1e-3:
            return cam_to_world
        uv = _project(c[None, :3], K)[0]
        if not (0 <= uv[0] <= width - 1 and 0 <= uv[1] <= height - 1):
            return cam_to_world
    return panned


def place_occluders(
    layout: SceneLayout,
    cam_to_world: np.ndarray,
    difficulty: Difficulty,
    rng: np.random.Generator,
) -> list[RenderObject]:
    """Occluders of one frame: boxes and cylinders standing between the camera and objects.

    Each occluder picks a target object and stands on the table on the target's side facing the
    camera (ground-plane direction to the camera), just clear of the target's footprint, with a
    half-width drawn relative to the target's footprint radius; its height puts its top on the
    line of sight from the camera to a drawn fraction (``occluder_height``) of the target's
    height, so about that fraction of the target hides behind it, whatever the view elevation.
    An occluder that would intersect another object's footprint slides towards the camera (up
    to 2 half-widths further); one that finds no free spot within 70 % of the way to the
    camera is dropped.
    Occluders carry instance id 0 (like the table) and no part id. Draws nothing when the
    difficulty has no occluders.

    Returns:
        The occluders as render objects.
    """
    if not difficulty.occludes:
        return []
    lo, hi = difficulty.occluders
    count = int(rng.integers(lo, hi + 1))
    eye = cam_to_world[:3, 3]
    positions = np.array([o.obj_to_world[:3, 3] for o in layout.objects])
    radii = np.array([_footprint(o.shape) for o in layout.objects])
    out: list[RenderObject] = []
    placed_occluders: list[tuple[np.ndarray, float]] = []
    for _ in range(count):
        k = int(rng.integers(len(layout.objects)))
        hidden = float(rng.uniform(*difficulty.occluder_height))
        half = float(radii[k] * rng.uniform(*difficulty.occluder_width))
        gap = float(rng.uniform(0.01, 0.05))
        cylinder = bool(rng.random() < 0.5)
        color = rng.integers(40, 220, size=3)
        heading = float(rng.uniform(0, np.pi))
        towards = (eye - positions[k])[[0, 2]]
        distance_to_eye = float(np.linalg.norm(towards))
        if distance_to_eye < 1e-6:
            continue
        towards /= distance_to_eye
        others = [j for j in range(len(layout.objects)) if j != k]
        spot = None
        for step in (0.0, 0.5, 1.0, 2.0):  # slide towards the camera until clear of the others
            offset = radii[k] + half + gap + step * half
            if offset > 0.7 * distance_to_eye:
                break
            here = positions[k][[0, 2]] + offset * towards
            clear = all(
                np.linalg.norm(here - positions[j][[0, 2]]) >= radii[j] + half for j in others
            ) and all(np.linalg.norm(here - q) >= r + half for q, r in placed_occluders)
            if clear:
                spot = here
                break
        if spot is None:
            continue
        # the top sits on the line of sight from the eye to height `hidden` of the target
        aim = hidden * float(layout.objects[k].shape.extents[1])
        height = aim + (eye[1] - aim) * offset / distance_to_eye
        if cylinder:
            mesh = trimesh.creation.cylinder(radius=half, height=height, sections=24)
            mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
        else:
            mesh = trimesh.creation.box((2 * half, height, 2 * half * 0.6))
        pose = trimesh.transformations.rotation_matrix(heading, [0, 1, 0])
        pose[:3, 3] = [spot[0], height / 2.0, spot[1]]
        colors = np.tile(color.astype(np.uint8), (len(mesh.faces), 1))
        out.append(RenderObject(mesh, pose, face_colors=colors, instance_id=0))
        placed_occluders.append((spot, half))
    return out


def visible_fractions(
    layout: SceneLayout,
    silhouettes: Sequence[RayCaster],
    cam_to_world: np.ndarray,
    instance: np.ndarray,
    K: np.ndarray,
) -> np.ndarray:
    """Each object's visible fraction, as BOP's ``visib_fract``, truncation included.

    visible mask pixels / pixels of the object's unoccluded render. The unoccluded render
    ray casts the object alone through the same pixel grid, over its whole projected box,
    *also beyond the image border*: a truncated object's outside part counts as not visible
    (BOP renders its ``px_count_all`` inside the image only, so its ``visib_fract`` ignores
    truncation; here truncation is one of the controlled partial-observation effects).

    Args:
        layout: The scene.
        silhouettes: :func:`silhouette_casters` of the layout.
        cam_to_world: (4, 4) camera pose of the frame.
        instance: (H, W) instance map of the frame.
        K: (3, 3) intrinsics.

    Returns:
        (N,) float32 in [0, 1], in instance-id order (0 when the object is behind the camera).
    """
    counts = np.bincount(instance.ravel(), minlength=len(layout.objects) + 1)
    out = np.zeros(len(layout.objects), dtype=np.float32)
    for k, (placed, caster) in enumerate(zip(layout.objects, silhouettes, strict=True)):
        corners = _corners_in_camera(placed, cam_to_world)
        if np.any(corners[:, 2] <= 1e-3):
            continue
        uv = _project(corners, K)
        x0, y0 = np.floor(uv.min(0)).astype(int) - 2
        x1, y1 = np.ceil(uv.max(0)).astype(int) + 3
        window = K.copy()
        window[0, 2] -= x0
        window[1, 2] -= y0
        alone = caster.render(
            Camera(window, int(x1 - x0), int(y1 - y0), cam_to_world), untextured=True
        )
        full = int(np.count_nonzero(alone.instance == placed.instance_id))
        if full > 0:
            out[k] = min(1.0, counts[placed.instance_id] / full)
    return out


def drop_transparent_depth(
    depth: np.ndarray,
    instance: np.ndarray,
    layout: SceneLayout,
    difficulty: Difficulty,
    rng: np.random.Generator,
) -> np.ndarray:
    """Remove depth on the pixels of transparent categories with the difficulty's probability.

    Draws nothing when the difficulty has no transparent category or probability 0.
    """
    if not difficulty.drops_transparent_depth:
        return depth
    ids = [o.instance_id for o in layout.objects if o.shape.category in difficulty.transparent]
    lost = np.isin(instance, ids) & (rng.random(depth.shape) < difficulty.transparent_depth_missing)
    return np.where(lost, 0.0, depth)


def compute_label(
    layout: SceneLayout,
    cam_to_world: np.ndarray,
    instance: np.ndarray,
    K: np.ndarray,
    size: tuple[int, int],
    visib_fract: np.ndarray | None = None,
) -> dict:
    """The HouseCat6D ``labels/XXXXXX_label.pkl`` dict of one frame (HouseCat6D's label keys).

    Args:
        layout: The scene.
        cam_to_world: (4, 4) camera pose.
        instance: (H, W) instance-id map of the frame.
        K: (3, 3) intrinsics.
        size: (W, H).
        visib_fract: (N,) visible fractions (:func:`visible_fractions`), stored as the extra
            key ``visib_fract`` (real HouseCat6D labels do not have it).

    Returns:
        dict with ``class_ids`` (list[int], 1..10), ``instance_ids`` (list[int]),
        ``model_list`` (list[str]), ``bboxes`` (N, 4) int32 [y1, x1, y2, x2], ``rotations``
        (N, 3, 3) float32 object→camera, ``translations`` (N, 3) float32 metres, ``gt_scales``
        (N, 3) float32 metric extents, and ``visib_fract`` (N,) float32 when given.
    """
    world_to_cam = np.linalg.inv(cam_to_world)
    rotations, translations, scales, bboxes = [], [], [], []
    for placed in layout.objects:
        obj_to_cam = world_to_cam @ placed.obj_to_world
        rotations.append(obj_to_cam[:3, :3])
        translations.append(obj_to_cam[:3, 3])
        scales.append(placed.shape.extents)
        box = _bbox(instance == placed.instance_id)
        bboxes.append(
            box if box is not None else _projected_bbox(placed.shape, obj_to_cam, K, size)
        )
    label = {
        "class_ids": [class_id(o.shape.category) for o in layout.objects],
        "instance_ids": [o.instance_id for o in layout.objects],
        "model_list": [o.shape.name for o in layout.objects],
        "bboxes": np.asarray(bboxes, dtype=np.int32).reshape(-1, 4),
        "rotations": np.asarray(rotations, dtype=np.float32).reshape(-1, 3, 3),
        "translations": np.asarray(translations, dtype=np.float32).reshape(-1, 3),
        "gt_scales": np.asarray(scales, dtype=np.float32).reshape(-1, 3),
    }
    if visib_fract is not None:
        label["visib_fract"] = np.asarray(visib_fract, dtype=np.float32).reshape(-1)
    return label


def render_frame(
    layout: SceneLayout,
    caster: RayCaster,
    K: np.ndarray,
    size: tuple[int, int],
    rng: np.random.Generator,
    depth_noise: bool = True,
    difficulty: Difficulty | None = None,
    silhouettes: Sequence[RayCaster] | None = None,
) -> Frame:
    """Draw a camera, ray cast the frame, add sensor effects and compute its label.

    Random draws happen in a fixed order (camera, truncation, occluders, RGB noise, depth
    noise, transparent depth); a difficulty effect that is off draws nothing, so the
    ``clean`` preset reproduces the frames written before difficulty existed.

    Args:
        layout: The scene.
        caster: :func:`build_caster` of the layout.
        K: (3, 3) intrinsics.
        size: (W, H).
        rng: The frame's generator.
        depth_noise: Add sensor-like depth noise and holes (otherwise depth is the exact
            z-depth rounded to millimetres).
        difficulty: Occluders, truncation, transparent depth and noise (default ``clean``).
        silhouettes: :func:`silhouette_casters` of the layout (built when None).

    Returns:
        The frame; its label holds every object's ``visib_fract``.
    """
    difficulty = difficulty or PRESETS["clean"]
    width, height = size
    pose = sample_camera(layout, caster, K, size, rng)
    pose = truncate_view(layout, pose, K, size, difficulty, rng)
    occluders = place_occluders(layout, pose, difficulty, rng)
    frame_caster = build_caster(layout, occluders) if occluders else caster
    lighting = Lighting(
        position=tuple(layout.light_position), ambient=0.35, diffuse=0.65, specular=0.15
    )
    result = frame_caster.render(Camera(K, width, height, pose), lighting)
    rgb = result.rgb.astype(np.float64) + rng.normal(
        0.0, 2.0 * difficulty.noise_scale, size=result.rgb.shape
    )
    rgb = np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
    depth = result.depth
    if depth_noise:
        depth = add_depth_noise(depth, result.cos_incidence, rng, difficulty.noise_scale)
    depth = drop_transparent_depth(depth, result.instance, layout, difficulty, rng)
    depth_mm = np.rint(depth * 1000.0)
    depth_mm[(depth_mm < 0) | (depth_mm > 65535)] = 0
    parts = np.where(result.part > 0, result.part, 0).astype(np.uint8)
    instance = result.instance.astype(np.uint8)
    if silhouettes is None:
        silhouettes = silhouette_casters(layout)
    visib = visible_fractions(layout, silhouettes, pose, instance, K)
    label = compute_label(layout, pose, instance, K, size, visib)
    return Frame(rgb, depth_mm.astype(np.uint16), instance, parts, label, pose)


__all__ = [
    "CATEGORIES",
    "Frame",
    "PlacedObject",
    "SceneLayout",
    "add_depth_noise",
    "build_caster",
    "compute_label",
    "default_intrinsics",
    "drop_transparent_depth",
    "place_occluders",
    "render_frame",
    "sample_camera",
    "sample_layout",
    "silhouette_casters",
    "truncate_view",
    "visible_fractions",
]
