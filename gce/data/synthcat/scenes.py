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
(exclusive end, as NOCS' ``extract_bboxes``; the projected 3-D box when fully occluded).

World frame: the table top is the plane y = 0, +y up; objects stand upright (object +y = world
+y) with a random rotation about y.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import cv2
import numpy as np
import trimesh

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


def build_caster(layout: SceneLayout) -> RayCaster:
    """Ray caster over the table and the placed objects (table = instance 0, no parts)."""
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
    return RayCaster(objects, background=layout.background)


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
    depth: np.ndarray, cos_incidence: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """Sensor-like depth: z-dependent noise, holes at discontinuities, grazing angles, speckles.

    Args:
        depth: (H, W) clean z-depth in metres, 0 = no surface.
        cos_incidence: (H, W) |cos| between ray and surface normal.
        rng: The frame's generator.

    Returns:
        (H, W) noisy depth in metres, 0 = missing.
    """
    valid = depth > 0
    sigma = 0.0012 + 0.0019 * (depth - 0.4) ** 2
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


def compute_label(
    layout: SceneLayout,
    cam_to_world: np.ndarray,
    instance: np.ndarray,
    K: np.ndarray,
    size: tuple[int, int],
) -> dict:
    """The HouseCat6D ``labels/XXXXXX_label.pkl`` dict of one frame.

    Args:
        layout: The scene.
        cam_to_world: (4, 4) camera pose.
        instance: (H, W) instance-id map of the frame.
        K: (3, 3) intrinsics.
        size: (W, H).

    Returns:
        dict with ``class_ids`` (list[int], 1..10), ``instance_ids`` (list[int]),
        ``model_list`` (list[str]), ``bboxes`` (N, 4) int32 [y1, x1, y2, x2], ``rotations``
        (N, 3, 3) float32 object→camera, ``translations`` (N, 3) float32 metres, ``gt_scales``
        (N, 3) float32 metric extents.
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
    return {
        "class_ids": [class_id(o.shape.category) for o in layout.objects],
        "instance_ids": [o.instance_id for o in layout.objects],
        "model_list": [o.shape.name for o in layout.objects],
        "bboxes": np.asarray(bboxes, dtype=np.int32).reshape(-1, 4),
        "rotations": np.asarray(rotations, dtype=np.float32).reshape(-1, 3, 3),
        "translations": np.asarray(translations, dtype=np.float32).reshape(-1, 3),
        "gt_scales": np.asarray(scales, dtype=np.float32).reshape(-1, 3),
    }


def render_frame(
    layout: SceneLayout,
    caster: RayCaster,
    K: np.ndarray,
    size: tuple[int, int],
    rng: np.random.Generator,
    depth_noise: bool = True,
) -> Frame:
    """Draw a camera, ray cast the frame, add sensor effects and compute its label.

    Args:
        layout: The scene.
        caster: :func:`build_caster` of the layout.
        K: (3, 3) intrinsics.
        size: (W, H).
        rng: The frame's generator.
        depth_noise: Add sensor-like depth noise and holes (otherwise depth is the exact
            z-depth rounded to millimetres).

    Returns:
        The frame.
    """
    width, height = size
    pose = sample_camera(layout, caster, K, size, rng)
    lighting = Lighting(
        position=tuple(layout.light_position), ambient=0.35, diffuse=0.65, specular=0.15
    )
    result = caster.render(Camera(K, width, height, pose), lighting)
    rgb = result.rgb.astype(np.float64) + rng.normal(0.0, 2.0, size=result.rgb.shape)
    rgb = np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
    depth = result.depth
    if depth_noise:
        depth = add_depth_noise(depth, result.cos_incidence, rng)
    depth_mm = np.rint(depth * 1000.0)
    depth_mm[(depth_mm < 0) | (depth_mm > 65535)] = 0
    parts = np.where(result.part > 0, result.part, 0).astype(np.uint8)
    instance = result.instance.astype(np.uint8)
    label = compute_label(layout, pose, instance, K, size)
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
    "render_frame",
    "sample_camera",
    "sample_layout",
]
