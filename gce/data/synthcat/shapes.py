"""Procedural CAD models for the ten HouseCat6D categories (SynthCat).

Every instance is built with trimesh from per-category shape parameters drawn from a seeded
generator, so instances of one category differ in proportions and details but share their part
structure (a cup is a shell and a handle, a teapot a body, spout, handle and lid, ...).

Conventions follow HouseCat6D's ``obj_models_small_size_final``
(docs/reference-behaviour.md#housecat6d-layout):

- units are **metres**;
- the object frame is centred on the centre of the axis-aligned box, so the box extents are
  twice the per-axis maximum vertex coordinate (what HouseCat6D's ``vis_obj.py`` computes) and
  equal the label ``gt_scales``;
- **+y is up** (the object rests on the plane y = -extent_y / 2); bottle, can and glass are
  surfaces of revolution about y, the symmetric classes of AG-Pose and the HouseCat6D
  evaluation (docs/reference-behaviour.md#symmetric-classes). Long flat objects (remote, cutlery,
  tube, shoe) lie along z; the cup
  handle and the teapot spout point to +x.

Each face carries a *local* part id (0..P-1 within its category, the order of
:data:`PART_NAMES`); :func:`global_part_id` maps (category, local part) to the id written to
SynthCat's ``parts/*.png`` maps (0 = no object).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import cast, overload

import numpy as np
import trimesh

from gce.categories import HOUSECAT6D_CATEGORIES

#: HouseCat6D categories in the dataset's order; class id = index + 1.
CATEGORIES: tuple[str, ...] = HOUSECAT6D_CATEGORIES

#: Categories whose models are symmetric about their y axis (AG-Pose / HouseCat6D eval).
SYMMETRIC_CATEGORIES: frozenset[str] = frozenset({"bottle", "can", "glass"})

#: Part names per category; the local part id of a face is the index into this tuple.
PART_NAMES: dict[str, tuple[str, ...]] = {
    "box": ("body", "lid", "label"),
    "bottle": ("body", "neck", "cap", "label"),
    "can": ("body", "lid", "label"),
    "cup": ("outside", "inside", "handle"),
    "remote": ("body", "buttons", "power_button"),
    "teapot": ("body", "spout", "handle", "lid"),
    "cutlery": ("handle", "head"),
    "glass": ("bowl", "stem", "foot"),
    "shoe": ("sole", "upper", "collar", "opening"),
    "tube": ("body", "cap", "crimp"),
}

#: Base albedo (RGB, 0..255) of every part; instances jitter it a little, so a part has a
#: category-consistent colour and image features carry part semantics.
PART_COLORS: dict[str, tuple[tuple[int, int, int], ...]] = {
    "box": ((196, 154, 108), (150, 110, 70), (235, 235, 225)),
    "bottle": ((60, 140, 80), (70, 160, 95), (210, 40, 40), (240, 220, 120)),
    "can": ((200, 30, 40), (190, 190, 195), (245, 245, 245)),
    "cup": ((40, 90, 170), (235, 230, 215), (230, 170, 40)),
    "remote": ((45, 45, 50), (200, 200, 205), (220, 40, 40)),
    "teapot": ((235, 225, 200), (120, 60, 140), (60, 130, 130), (200, 120, 50)),
    "cutlery": ((90, 60, 40), (200, 205, 215)),
    "glass": ((150, 200, 220), (110, 160, 190), (80, 120, 160)),
    "shoe": ((240, 240, 240), (40, 70, 140), (220, 90, 30), (35, 30, 30)),
    "tube": ((245, 245, 250), (30, 120, 210), (180, 180, 190)),
}

_PART_OFFSETS: dict[str, int] = {}
_offset = 1
for _cat in CATEGORIES:
    _PART_OFFSETS[_cat] = _offset
    _offset += len(PART_NAMES[_cat])
#: Number of global part ids including 0 (= no object); fits a uint8 PNG.
NUM_GLOBAL_PARTS: int = _offset
del _offset, _cat

_SECTIONS = 48  # revolution sections: a multiple of 4, so the x / z extents equal the radius


def class_id(category: str) -> int:
    """HouseCat6D class id (1..10) of a category name."""
    return CATEGORIES.index(category) + 1


@overload
def global_part_id(category: str, local_part: int) -> int: ...
@overload
def global_part_id(category: str, local_part: np.ndarray) -> np.ndarray: ...
def global_part_id(category: str, local_part: int | np.ndarray) -> int | np.ndarray:
    """Global part id (1..NUM_GLOBAL_PARTS-1) of a category's local part id; 0 means none."""
    return _PART_OFFSETS[category] + local_part


@dataclass
class SynthShape:
    """One procedural CAD instance in its canonical frame.

    Attributes:
        category: HouseCat6D category name.
        index: Instance index within its category.
        name: Model stem ``<category>-synthNNN`` (exactly one ``-``, as HouseCat6D).
        mesh: Triangle mesh in metres, centred on its bounding-box centre.
        part_ids: (F,) uint8 local part id of every face.
        face_colors: (F, 3) uint8 albedo of every face.
    """

    category: str
    index: int
    name: str
    mesh: trimesh.Trimesh
    part_ids: np.ndarray
    face_colors: np.ndarray

    @property
    def extents(self) -> np.ndarray:
        """(3,) metric box extents along the object's x, y, z axes (HouseCat6D ``gt_scales``)."""
        return 2.0 * np.abs(self.mesh.vertices).max(axis=0)


# ----------------------------------------------------------------------------- primitives


def _rot(axis: str, degrees: float) -> np.ndarray:
    vec = {"x": [1, 0, 0], "y": [0, 1, 0], "z": [0, 0, 1]}[axis]
    return trimesh.transformations.rotation_matrix(np.radians(degrees), vec)


def _moved(mesh: trimesh.Trimesh, offset: tuple[float, float, float]) -> trimesh.Trimesh:
    mesh.apply_translation(offset)
    return mesh


def _revolve(profile: list[tuple[float, float]], sections: int = _SECTIONS) -> trimesh.Trimesh:
    """Closed surface of revolution about +y of a (radius, height) profile whose ends are on y."""
    mesh = trimesh.creation.revolve(np.asarray(profile, dtype=np.float64), sections=sections)
    mesh.apply_transform(_rot("x", -90.0))  # trimesh revolves about z; map z to y
    return mesh


def _chamfer_box(extents: tuple[float, float, float], chamfer: float) -> trimesh.Trimesh:
    """Convex box with chamfered corners, centred on the origin."""
    half = np.asarray(extents, dtype=np.float64) / 2.0
    c = min(chamfer, 0.45 * float(half.min()))
    points = []
    for sign in np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T:
        for axis in range(3):
            p = half.copy()
            p[axis] -= c
            points.append(sign * p)
    return trimesh.convex.convex_hull(np.asarray(points))


def _ellipsoid(radii: tuple[float, float, float], subdivisions: int = 3) -> trimesh.Trimesh:
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    mesh.apply_scale(radii)
    return mesh


def _cylinder_y(radius: float, height: float, sections: int = 24) -> trimesh.Trimesh:
    """Cylinder along y centred on the origin."""
    mesh = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    mesh.apply_transform(_rot("x", -90.0))
    return mesh


def _sweep(
    path: np.ndarray, radii: np.ndarray | float, sections: int = 16, flat: float = 1.0
) -> trimesh.Trimesh:
    """Closed tube of (per-point) radius swept along a 3-D polyline, capped at both ends.

    Args:
        path: (P, 3) points of the centre line.
        radii: Radius per point, or one radius.
        sections: Points per ring.
        flat: Ratio of the ring's second semi-axis to the first (1 = circular).
    """
    path = np.asarray(path, dtype=np.float64)
    radii = np.broadcast_to(np.asarray(radii, dtype=np.float64), (len(path),))
    tangents = np.gradient(path, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    # parallel-transport frame, started from the axis least aligned with the first tangent
    ref = np.eye(3)[np.argmin(np.abs(tangents[0]))]
    normal = np.cross(tangents[0], ref)
    normal /= np.linalg.norm(normal)
    angles = np.linspace(0.0, 2.0 * np.pi, sections, endpoint=False)
    rings = []
    for i, t in enumerate(tangents):
        normal = normal - np.dot(normal, t) * t
        normal /= np.linalg.norm(normal)
        binormal = np.cross(t, normal)
        ring = path[i] + radii[i] * (
            np.cos(angles)[:, None] * normal + flat * np.sin(angles)[:, None] * binormal
        )
        rings.append(ring)
    vertices = np.concatenate([*rings, path[:1], path[-1:]])
    faces = []
    n = sections
    for i in range(len(path) - 1):
        for j in range(n):
            a, b = i * n + j, i * n + (j + 1) % n
            c, d = a + n, b + n
            faces += [[a, b, d], [a, d, c]]
    first, last = len(path) * n, len(path) * n + 1
    for j in range(n):
        faces.append([first, (j + 1) % n, j])
        top = (len(path) - 1) * n
        faces.append([last, top + j, top + (j + 1) % n])
    mesh = trimesh.Trimesh(vertices, np.asarray(faces), process=False)
    trimesh.repair.fix_normals(mesh)
    return mesh


def _loft(sections: list[np.ndarray]) -> trimesh.Trimesh:
    """Closed mesh through a list of (S, 3) rings with equal point counts, capped at both ends."""
    n = len(sections[0])
    vertices = np.concatenate(
        [*sections, sections[0].mean(0, keepdims=True), sections[-1].mean(0, keepdims=True)]
    )
    faces = []
    for i in range(len(sections) - 1):
        for j in range(n):
            a, b = i * n + j, i * n + (j + 1) % n
            faces += [[a, b, b + n], [a, b + n, a + n]]
    first, last = len(sections) * n, len(sections) * n + 1
    top = (len(sections) - 1) * n
    for j in range(n):
        faces.append([first, (j + 1) % n, j])
        faces.append([last, top + j, top + (j + 1) % n])
    mesh = trimesh.Trimesh(vertices, np.asarray(faces), process=False)
    trimesh.repair.fix_normals(mesh)
    return mesh


def _arc(
    center: tuple[float, float], radius: tuple[float, float], a0: float, a1: float, n: int = 24
) -> np.ndarray:
    """Points of an elliptic arc in the xy plane (z = 0), angles in degrees."""
    t = np.radians(np.linspace(a0, a1, n))
    return np.stack(
        [center[0] + radius[0] * np.cos(t), center[1] + radius[1] * np.sin(t), np.zeros(n)], 1
    )


# ----------------------------------------------------------------------------- categories

Parts = list[tuple[trimesh.Trimesh, int | np.ndarray]]


def _box(rng: np.random.Generator) -> Parts:
    w, h, d = rng.uniform(0.08, 0.24), rng.uniform(0.04, 0.14), rng.uniform(0.06, 0.18)
    body = _chamfer_box((w, h, d), 0.003)
    lid_h = h * rng.uniform(0.15, 0.3)
    # the lid's top sits 1 mm above the body's, so the two never share a visible plane
    lid = _chamfer_box((w + 0.004, lid_h, d + 0.004), 0.002)
    _moved(lid, (0, h / 2 - lid_h / 2 + 0.001, 0))
    label_h = (h - lid_h) * rng.uniform(0.4, 0.7)
    label = trimesh.creation.box((w * rng.uniform(0.4, 0.8), label_h, 0.002))
    _moved(label, (0, -lid_h / 2, d / 2 + 0.0005))
    return [(body, 0), (lid, 1), (label, 2)]


def _bottle(rng: np.random.Generator) -> Parts:
    height = rng.uniform(0.18, 0.32)
    r = rng.uniform(0.028, 0.045)
    body_h = height * rng.uniform(0.5, 0.68)
    shoulder_h = height * rng.uniform(0.1, 0.2)
    neck_r = r * rng.uniform(0.28, 0.42)
    cap_h = height * rng.uniform(0.05, 0.08)
    neck_top = height - cap_h * 0.7
    body = _revolve([(0, 0), (0.93 * r, 0), (r, 0.01), (r, body_h), (0, body_h)])
    neck = _revolve(
        [
            (0, body_h),
            (r, body_h),
            (neck_r * 1.6, body_h + shoulder_h * 0.8),
            (neck_r, body_h + shoulder_h),
            (neck_r, neck_top),
            (0, neck_top),
        ]
    )
    cap_r = neck_r * rng.uniform(1.1, 1.3)
    cap = _revolve([(0, height - cap_h), (cap_r, height - cap_h), (cap_r, height), (0, height)])
    y0 = body_h * rng.uniform(0.15, 0.35)
    y1 = body_h * rng.uniform(0.7, 0.9)
    label = _revolve([(0, y0), (r + 0.001, y0), (r + 0.001, y1), (0, y1)])
    return [(body, 0), (neck, 1), (cap, 2), (label, 3)]


def _can(rng: np.random.Generator) -> Parts:
    r, height = rng.uniform(0.028, 0.045), rng.uniform(0.08, 0.16)
    bevel = rng.uniform(0.004, 0.01)
    body = _revolve(
        [
            (0, 0),
            (0.86 * r, 0),
            (r, bevel),
            (r, height - bevel),
            (0.9 * r, height - 0.002),
            (0, height - 0.002),
        ]
    )
    lid = _revolve([(0, height - 0.004), (0.9 * r, height - 0.004), (0.9 * r, height), (0, height)])
    y0, y1 = height * rng.uniform(0.15, 0.3), height * rng.uniform(0.7, 0.85)
    label = _revolve([(0, y0), (r + 0.0008, y0), (r + 0.0008, y1), (0, y1)])
    return [(body, 0), (lid, 1), (label, 2)]


def _cup(rng: np.random.Generator) -> Parts:
    top_r, height = rng.uniform(0.035, 0.05), rng.uniform(0.07, 0.11)
    bottom_r = top_r * rng.uniform(0.75, 1.0)
    wall, floor = rng.uniform(0.003, 0.005), rng.uniform(0.005, 0.009)
    shell = _revolve(
        [
            (0, 0),
            (bottom_r, 0),
            (top_r, height),
            (top_r - wall, height),
            (bottom_r - wall, floor),
            (0, floor),
        ]
    )
    # faces whose normal points to the axis, or up from below the rim, are the inside
    centers, normals = shell.triangles_center, shell.face_normals
    radial = centers[:, [0, 2]] / np.maximum(
        np.linalg.norm(centers[:, [0, 2]], axis=1, keepdims=True), 1e-9
    )
    inward = (normals[:, [0, 2]] * radial).sum(1) < -0.2
    floor_up = (normals[:, 1] > 0.5) & (centers[:, 1] < height - 1e-4)
    shell_parts = np.where(inward | floor_up, 1, 0)
    y_top, y_bot = height * rng.uniform(0.75, 0.88), height * rng.uniform(0.2, 0.35)
    reach = rng.uniform(0.018, 0.03)

    def radius_at(y: float) -> float:
        return bottom_r + (top_r - bottom_r) * y / height - wall / 2

    mid_y, half = (y_top + y_bot) / 2, (y_top - y_bot) / 2
    arc = _arc((radius_at(mid_y), mid_y), (reach, half), -90, 90)
    arc[0, 0], arc[-1, 0] = radius_at(y_bot), radius_at(y_top)
    handle = _sweep(arc, rng.uniform(0.004, 0.007), flat=rng.uniform(0.6, 1.0))
    return [(shell, shell_parts), (handle, 2)]


def _remote(rng: np.random.Generator) -> Parts:
    length, width, thick = (
        rng.uniform(0.14, 0.22),
        rng.uniform(0.04, 0.06),
        rng.uniform(0.015, 0.025),
    )
    body = _chamfer_box((width, thick, length), rng.uniform(0.003, 0.008))
    parts: Parts = [(body, 0)]
    rows, cols = int(rng.integers(3, 7)), int(rng.integers(2, 4))
    button_r = min(width / (2.8 * cols), rng.uniform(0.003, 0.005))
    xs = np.linspace(-width * 0.3, width * 0.3, cols)
    zs = np.linspace(-length * 0.35, length * 0.15, rows)
    for z in zs:
        for x in xs:
            button = _moved(_cylinder_y(button_r, 0.004, 12), (x, thick / 2, z))
            parts.append((button, 1))
    power = _moved(_cylinder_y(button_r * 1.4, 0.004, 16), (width * 0.25, thick / 2, length * 0.36))
    parts.append((power, 2))
    return parts


def _teapot(rng: np.random.Generator) -> Parts:
    r, height = rng.uniform(0.06, 0.09), rng.uniform(0.08, 0.13)
    bottom_r, top_r = r * rng.uniform(0.6, 0.8), r * rng.uniform(0.4, 0.55)
    ys = np.linspace(0, 1, 13)
    profile = [(0.0, 0.0)]
    for s in ys:
        # bulge profile from the bottom radius through r to the opening radius
        bulge = np.sin(np.pi * s) * (r - max(bottom_r, top_r) * 0.8)
        profile.append((bottom_r + (top_r - bottom_r) * s + bulge, s * height))
    profile.append((0.0, height))
    body = _revolve(profile)
    lid_h = height * rng.uniform(0.12, 0.22)
    lid = _revolve(
        [
            (0, height - 0.002),
            (top_r * 1.05, height - 0.002),
            (top_r * 0.7, height + lid_h * 0.6),
            (top_r * 0.2, height + lid_h * 0.75),
            (top_r * 0.2, height + lid_h * 0.8),
            (top_r * 0.3, height + lid_h),
            (0, height + lid_h),
        ]
    )
    spout_len = rng.uniform(0.06, 0.1)
    base_y = height * rng.uniform(0.25, 0.4)
    t = np.linspace(0, 1, 14)
    rise = rng.uniform(0.5, 0.9)
    spout_path = np.stack(
        [r * 0.7 + spout_len * t, base_y + spout_len * rise * t**1.5, np.zeros_like(t)], 1
    )
    spout = _sweep(spout_path, np.linspace(0.016, 0.007, len(t)) * (r / 0.075))
    handle_y_top, handle_y_bot = height * 0.8, height * 0.25
    mid, half = (handle_y_top + handle_y_bot) / 2, (handle_y_top - handle_y_bot) / 2
    arc = _arc((-r * 0.85, mid), (rng.uniform(0.03, 0.05), half), 90, 270)
    handle = _sweep(arc, rng.uniform(0.006, 0.009), flat=0.7)
    return [(body, 0), (spout, 1), (handle, 2), (lid, 3)]


def _cutlery(rng: np.random.Generator) -> Parts:
    handle_len = rng.uniform(0.08, 0.12)
    handle_w, thick = rng.uniform(0.012, 0.02), rng.uniform(0.003, 0.006)
    handle = _moved(_chamfer_box((handle_w, thick, handle_len), 0.0015), (0, 0, -handle_len / 2))
    kind = int(rng.integers(3))  # spoon, fork, knife: same handle + head structure
    head_len = rng.uniform(0.05, 0.08)
    if kind == 0:
        head = _ellipsoid((rng.uniform(0.016, 0.024), thick * 0.9, head_len / 2), 2)
        _moved(head, (0, 0, head_len / 2 - 0.004))
        return [(handle, 0), (head, 1)]
    if kind == 1:
        neck_w = handle_w * 1.2
        neck = _moved(
            trimesh.creation.box((neck_w, thick * 0.8, head_len * 0.35)), (0, 0, head_len * 0.17)
        )
        parts: Parts = [(handle, 0), (neck, 1)]
        n_tines = int(rng.integers(3, 5))
        tine_w = neck_w / (2 * n_tines - 1)
        for k in range(n_tines):
            x = -neck_w / 2 + tine_w / 2 + 2 * k * tine_w
            tine = trimesh.creation.box((tine_w, thick * 0.8, head_len * 0.68))
            parts.append((_moved(tine, (x, 0, head_len * 0.66)), 1))
        return parts
    blade_w = rng.uniform(0.015, 0.024)
    outline = np.array(
        [[-blade_w / 2, 0], [blade_w / 2, 0], [blade_w / 2, head_len * 0.7], [0, head_len]]
    )
    blade_pts = np.concatenate(
        [
            np.c_[outline[:, 0], np.full(4, -thick * 0.3), outline[:, 1]],
            np.c_[outline[:, 0], np.full(4, thick * 0.3), outline[:, 1]],
        ]
    )
    return [(handle, 0), (trimesh.convex.convex_hull(blade_pts), 1)]


def _glass(rng: np.random.Generator) -> Parts:
    foot_r, foot_h = rng.uniform(0.025, 0.04), rng.uniform(0.003, 0.006)
    stem_h, stem_r = rng.uniform(0.004, 0.08), rng.uniform(0.004, 0.007)
    bowl_h, rim_r = rng.uniform(0.06, 0.11), rng.uniform(0.03, 0.045)
    base_r = rim_r * rng.uniform(0.35, 0.9)
    wall = rng.uniform(0.0015, 0.003)
    y0 = foot_h + stem_h
    foot = _revolve([(0, 0), (foot_r, 0), (foot_r, foot_h), (0, foot_h)])
    stem = _revolve(
        [(0, foot_h - 0.001), (stem_r, foot_h - 0.001), (stem_r, y0 + 0.001), (0, y0 + 0.001)]
    )
    bowl = _revolve(
        [
            (0, y0),
            (base_r, y0),
            (rim_r, y0 + bowl_h),
            (rim_r - wall, y0 + bowl_h),
            (base_r - wall, y0 + wall * 2),
            (0, y0 + wall * 2),
        ]
    )
    return [(bowl, 0), (stem, 1), (foot, 2)]


def _shoe(rng: np.random.Generator) -> Parts:
    length, width = rng.uniform(0.22, 0.3), rng.uniform(0.08, 0.11)
    height, sole_h = rng.uniform(0.07, 0.12), rng.uniform(0.01, 0.025)
    t = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    # sole outline: an ellipse widened at the toe (+z)
    x = width / 2 * np.cos(t) * (1 + 0.12 * np.sin(t))
    z = length / 2 * np.sin(t)
    sole = trimesh.convex.convex_hull(
        np.concatenate([np.c_[x, np.zeros(40), z], np.c_[x, np.full(40, sole_h), z]])
    )
    upper = trimesh.creation.icosphere(subdivisions=3)
    u = upper.vertices
    u = np.sign(u) * np.abs(u) ** 0.6  # fuller than an ellipsoid: a superellipsoid-like last
    u[:, 1] = np.maximum(u[:, 1], 0.0)  # flat bottom on the sole
    toe_drop = rng.uniform(0.45, 0.65)
    u[:, 1] *= 1.0 - toe_drop * (u[:, 2] + 1) / 2  # low toe (+z), high heel
    upper.vertices = u * [width * 0.46, height - sole_h, length * 0.47] + [0, sole_h - 0.001, 0]
    collar_z = -length * rng.uniform(0.15, 0.22)
    top = 1.0 - toe_drop * (collar_z / (length * 0.47) + 1) / 2
    collar_y = (height - sole_h) * top * 0.97 + sole_h
    radii = (width * rng.uniform(0.28, 0.34), length * rng.uniform(0.14, 0.18))
    ring = _arc((0, 0), radii, 0, 360, 33)[:-1]
    ring = np.c_[ring[:, 0], np.zeros(len(ring)), ring[:, 1]] + [0, collar_y, collar_z]
    collar = _sweep(np.concatenate([ring, ring[:1]]), rng.uniform(0.006, 0.01), 10)
    opening = _ellipsoid((radii[0], 0.004, radii[1]), 2)
    _moved(opening, (0, collar_y, collar_z))
    return [(sole, 0), (upper, 1), (collar, 2), (opening, 3)]


def _tube(rng: np.random.Generator) -> Parts:
    length, r = rng.uniform(0.12, 0.2), rng.uniform(0.014, 0.024)
    t = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    rings = []
    for s in np.linspace(0, 1, 10):
        a = r + (np.pi * r / 2 - r) * s
        b = r + (0.0015 - r) * s**0.7
        rings.append(np.c_[a * np.cos(t), b * np.sin(t), np.full(24, length * (s - 0.5))])
    body = _loft(rings)
    cap_len, cap_r = rng.uniform(0.012, 0.025), r * rng.uniform(0.6, 0.9)
    cap = trimesh.creation.cylinder(radius=cap_r, height=cap_len, sections=24)
    _moved(cap, (0, 0, -length / 2 - cap_len / 2 + 0.001))
    crimp = trimesh.creation.box((np.pi * r + 0.002, 0.003, 0.012))
    _moved(crimp, (0, 0, length / 2 - 0.004))
    return [(body, 0), (cap, 1), (crimp, 2)]


_BUILDERS: dict[str, Callable[[np.random.Generator], Parts]] = {
    "box": _box,
    "bottle": _bottle,
    "can": _can,
    "cup": _cup,
    "remote": _remote,
    "teapot": _teapot,
    "cutlery": _cutlery,
    "glass": _glass,
    "shoe": _shoe,
    "tube": _tube,
}


def model_name(category: str, index: int) -> str:
    """Model stem ``<category>-synthNNN`` of an instance (HouseCat6D naming, one ``-``)."""
    return f"{category}-synth{index:03d}"


def build_instance(category: str, index: int, seed: int) -> SynthShape:
    """Build one procedural instance, deterministically from (category, index, seed).

    Instance ``index`` does not depend on how many instances are built, so adding held-out
    instances never changes the training ones.

    Args:
        category: One of :data:`CATEGORIES`.
        index: Instance index within the category (>= 0).
        seed: Dataset seed.

    Returns:
        The instance, centred on its bounding-box centre, in metres.
    """
    if category not in _BUILDERS:
        raise ValueError(f"unknown SynthCat category {category!r}; expected one of {CATEGORIES}")
    rng = np.random.default_rng(np.random.SeedSequence([seed, class_id(category), index, 7]))
    parts = _BUILDERS[category](rng)
    meshes, ids = [], []
    for mesh, part in parts:
        meshes.append(mesh)
        ids.append(np.broadcast_to(np.asarray(part, dtype=np.uint8), (len(mesh.faces),)))
    merged = cast(trimesh.Trimesh, trimesh.util.concatenate(meshes))
    mesh = trimesh.Trimesh(merged.vertices, merged.faces, process=False)
    part_ids = np.concatenate(ids).astype(np.uint8)
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    base = np.asarray(PART_COLORS[category], dtype=np.float64)
    # brightness jitter per part plus a slight tint: instances differ, part colours stay
    jitter = rng.uniform(0.85, 1.1, size=(len(base), 1)) * rng.uniform(0.97, 1.03, size=base.shape)
    palette = np.clip(base * jitter, 0, 255).round().astype(np.uint8)
    return SynthShape(
        category=category,
        index=index,
        name=model_name(category, index),
        mesh=mesh,
        part_ids=part_ids,
        face_colors=palette[part_ids],
    )


def export_model(shape: SynthShape, models_root: str | os.PathLike[str]) -> None:
    """Write ``<root>/<cat>/<cat>-<name>.obj`` and the per-face ``<cat>-<name>.parts.npy``.

    The OBJ holds geometry only (no normals, no materials), like HouseCat6D's models; the face
    order is preserved, so row f of ``.parts.npy`` is the local part id of the OBJ's face f.
    """
    from pathlib import Path

    folder = Path(models_root) / shape.category
    folder.mkdir(parents=True, exist_ok=True)
    text = trimesh.exchange.obj.export_obj(
        shape.mesh, include_normals=False, include_color=False, include_texture=False, digits=8
    )
    (folder / f"{shape.name}.obj").write_text(text)
    np.save(folder / f"{shape.name}.parts.npy", shape.part_ids)
