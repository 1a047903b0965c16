"""Ray-cast RGB-D renderer over trimesh + embreex, for SynthCat and the semantic prototypes.

One ray per pixel through a pinhole camera in the OpenCV convention (x right, y down, z
forward). The first hit gives, exactly (no back-projection error,
docs/reference-behaviour.md#rendering): the 3-D point,
z-depth, the hit object's instance id, the hit face and its part id. Colour is simple shading
with one point light, ``albedo · (ambient + diffuse · max(0, n·l)) + specular · (n·h)^shininess``
(PyTorch3D-like defaults), double-sided. ``untextured=True`` ignores face colours
and textures (a uniform grey albedo): the untextured renders of the paper's semantic-prototype
construction (GCE-Pose appendix, "for each object instance without texture").

Pixel convention: by default pixel (u, v) is sampled at ``u + pixel_offset`` with
``pixel_offset = 0``, so that HouseCat6D's back-projection ``x = (u - cx)·z/fx`` (no half-pixel
offset, docs/reference-behaviour.md#pixel-grid) lands exactly on the ray's hit; pass
``pixel_offset=0.5`` for
the pixel-centre convention of the semantic-prototype renders.

Embree is required: trimesh's pure-NumPy fallback takes ~160 s per 640×480 frame
(docs/reference-behaviour.md#ray-casting-speed),
so a missing ``embreex`` is an error, never a silent fallback.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import trimesh

from gce.errors import UserError

#: texture(points in the object's frame (M, 3), face indices (M,)) -> (M, 3) RGB in [0, 1].
TextureFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


class RendererUnavailableError(UserError):
    """The embree ray caster (``embreex``) is not importable."""


def _require_embree() -> type:
    try:
        import embreex  # noqa: F401
        from trimesh.ray.ray_pyembree import RayMeshIntersector
    except ImportError as exc:
        raise RendererUnavailableError(
            "gce.render.raycast needs the embree ray caster, but 'embreex' cannot be imported "
            f"({exc}). Install it with `pip install embreex rtree` (a dependency of gce). "
            "trimesh's pure-NumPy fallback is not used: it takes minutes per frame."
        ) from exc
    if not trimesh.ray.has_embree:
        raise RendererUnavailableError(
            "trimesh reports that embree is unavailable (trimesh.ray.has_embree is False). "
            "Install a working embreex with `pip install -U embreex` and check "
            "`python -c 'import embreex'`."
        )
    return RayMeshIntersector


@dataclass
class RenderObject:
    """One mesh placed in the world.

    Attributes:
        mesh: Triangle mesh in its own (object) frame.
        pose: (4, 4) object-to-world transform (rotation + translation, no scale needed).
        face_colors: (F, 3) albedo per face, uint8 0..255 or float 0..1; ``None`` = grey.
        texture: Albedo as a function of the object-frame hit point and face index; used
            instead of ``face_colors`` when given.
        part_ids: (F,) integer part id per face; ``None`` gives part -1.
        instance_id: Value written to the instance map for this object's pixels.
    """

    mesh: trimesh.Trimesh
    pose: np.ndarray = field(default_factory=lambda: np.eye(4))
    face_colors: np.ndarray | None = None
    texture: TextureFn | None = None
    part_ids: np.ndarray | None = None
    instance_id: int = 0


@dataclass
class Camera:
    """A pinhole camera in the OpenCV convention.

    Attributes:
        K: (3, 3) intrinsics.
        width: Image width in pixels.
        height: Image height in pixels.
        cam_to_world: (4, 4) camera-to-world pose (columns: camera x right, y down, z forward,
            and the camera centre).
        pixel_offset: Sub-pixel position sampled in each pixel (0 = HouseCat6D convention,
            0.5 = pixel centres).
    """

    K: np.ndarray
    width: int
    height: int
    cam_to_world: np.ndarray = field(default_factory=lambda: np.eye(4))
    pixel_offset: float = 0.0

    @property
    def world_to_cam(self) -> np.ndarray:
        """(4, 4) world-to-camera transform."""
        return np.linalg.inv(self.cam_to_world)


@dataclass
class Lighting:
    """Point light and shading weights.

    Attributes:
        position: (3,) light position in the world; ``None`` puts it at the camera centre.
        ambient: Ambient weight.
        diffuse: Lambertian weight.
        specular: Blinn-Phong weight (white highlight).
        shininess: Blinn-Phong exponent.
    """

    position: tuple[float, float, float] | None = None
    ambient: float = 0.5
    diffuse: float = 0.3
    specular: float = 0.2
    shininess: float = 64.0


@dataclass
class RenderResult:
    """Per-pixel outputs of one render (H rows, W columns).

    The per-hit arrays (``pixel_index``, ``hit_*``) hold one row per ray that hit, in
    increasing pixel order; the full (H, W, ...) maps of them are built on first access.

    Attributes:
        rgb: (H, W, 3) uint8 shaded colour; background where nothing was hit.
        depth: (H, W) float64 z-depth in metres (camera z of the hit), 0 where nothing was hit.
        instance: (H, W) int32 instance id of the hit object, 0 where nothing was hit.
        part: (H, W) int32 part id of the hit face, -1 where no hit or no part ids.
        cos_incidence: (H, W) float64 |cos| of the angle between ray and normal (0 where no hit).
        pixel_index: (M,) flat index (row · W + column) of every pixel whose ray hit.
        hit_object: (M,) index into the rendered object list of each hit.
        hit_face: (M,) face index within the hit object's mesh.
        hit_points_world: (M, 3) float64 exact hit points in the world frame.
        hit_points_camera: (M, 3) float64 the same points in the camera frame.
        hit_normals_world: (M, 3) float64 unit face normals, turned towards the camera.
    """

    rgb: np.ndarray
    depth: np.ndarray
    instance: np.ndarray
    part: np.ndarray
    cos_incidence: np.ndarray
    pixel_index: np.ndarray
    hit_object: np.ndarray
    hit_face: np.ndarray
    hit_points_world: np.ndarray
    hit_points_camera: np.ndarray
    hit_normals_world: np.ndarray

    def _map(self, values: np.ndarray, fill: float) -> np.ndarray:
        H, W = self.depth.shape
        out = np.full((H * W, *values.shape[1:]), fill, dtype=values.dtype)
        out[self.pixel_index] = values
        return out.reshape(H, W, *values.shape[1:])

    @property
    def hit(self) -> np.ndarray:
        """(H, W) bool, True where a ray hit a surface."""
        return self._map(np.ones(len(self.pixel_index), bool), False)

    @property
    def object_index(self) -> np.ndarray:
        """(H, W) int32 index into the rendered object list, -1 where no hit."""
        return self._map(self.hit_object.astype(np.int32), -1)

    @property
    def face_index(self) -> np.ndarray:
        """(H, W) int32 face index within the hit object's mesh, -1 where no hit."""
        return self._map(self.hit_face.astype(np.int32), -1)

    @property
    def points_world(self) -> np.ndarray:
        """(H, W, 3) float64 exact hit points in the world frame (0 where no hit)."""
        return self._map(self.hit_points_world, 0.0)

    @property
    def points_camera(self) -> np.ndarray:
        """(H, W, 3) float64 exact hit points in the camera frame (0 where no hit)."""
        return self._map(self.hit_points_camera, 0.0)

    @property
    def normals_world(self) -> np.ndarray:
        """(H, W, 3) float64 unit normals facing the camera (0 where no hit)."""
        return self._map(self.hit_normals_world, 0.0)


def look_at(
    eye: Sequence[float], target: Sequence[float], up: Sequence[float] = (0.0, 1.0, 0.0)
) -> np.ndarray:
    """Camera-to-world pose of an OpenCV camera at ``eye`` looking at ``target``.

    Forward f = normalise(target - eye), right r = normalise(f × up), true up u' = r × f; the
    camera axes are (r, -u', f) (docs/reference-behaviour.md#prototype-cameras).

    Args:
        eye: (3,) camera centre in the world.
        target: (3,) point the optical axis goes through.
        up: (3,) world up direction; must not be parallel to the viewing direction.

    Returns:
        (4, 4) camera-to-world transform.
    """
    eye_v = np.asarray(eye, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - eye_v
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(up, dtype=np.float64))
    norm = np.linalg.norm(right)
    if norm < 1e-9:
        raise ValueError("look_at: the up vector is parallel to the viewing direction")
    right /= norm
    true_up = np.cross(right, forward)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, -true_up, forward, eye_v
    return pose


def intrinsics_from_fov(width: int, height: int, fov_degrees: float) -> np.ndarray:
    """K with square pixels, horizontal field of view ``fov_degrees`` and centre (W/2, H/2)."""
    f = width / (2.0 * np.tan(np.radians(fov_degrees) / 2.0))
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def _rotate(points: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """``points @ rotation.T`` for (N, 3) points.

    einsum, because numpy's matmul with a 3×3 operand is ~6× slower on (N, 3) arrays here.
    """
    return np.einsum("ij,kj->ik", points, rotation)


def _unit_rows(vectors: np.ndarray) -> np.ndarray:
    norm = np.sqrt(np.einsum("ij,ij->i", vectors, vectors))
    return vectors / np.maximum(norm, 1e-300)[:, None]


def _albedo_table(obj: RenderObject) -> np.ndarray | None:
    if obj.face_colors is None:
        return None
    colors = np.asarray(obj.face_colors)
    if colors.shape != (len(obj.mesh.faces), 3):
        raise ValueError(
            f"face_colors has shape {colors.shape}, expected ({len(obj.mesh.faces)}, 3)"
        )
    if np.issubdtype(colors.dtype, np.integer):
        return colors.astype(np.float64) / 255.0
    return colors.astype(np.float64)


class RayCaster:
    """A static set of objects with one embree BVH, rendered from any number of cameras.

    Args:
        objects: The meshes with their poses, colours / textures, part and instance ids.
        background: RGB (0..255) of pixels where no ray hits.
    """

    def __init__(
        self, objects: Sequence[RenderObject], background: tuple[int, int, int] = (255, 255, 255)
    ) -> None:
        intersector_cls = _require_embree()
        if not objects:
            raise ValueError("RayCaster needs at least one object")
        self.objects = list(objects)
        self.background = np.asarray(background, dtype=np.float64) / 255.0
        vertices, faces, owner, counts = [], [], [], []
        offset = 0
        for k, obj in enumerate(self.objects):
            pose = np.asarray(obj.pose, dtype=np.float64)
            v = _rotate(np.asarray(obj.mesh.vertices, np.float64), pose[:3, :3]) + pose[:3, 3]
            vertices.append(v)
            faces.append(np.asarray(obj.mesh.faces) + offset)
            owner.append(np.full(len(obj.mesh.faces), k, dtype=np.int32))
            counts.append(len(obj.mesh.faces))
            offset += len(v)
            if obj.part_ids is not None and len(obj.part_ids) != len(obj.mesh.faces):
                raise ValueError(
                    f"object {k}: {len(obj.part_ids)} part ids for {len(obj.mesh.faces)} faces"
                )
        self._mesh = trimesh.Trimesh(np.concatenate(vertices), np.concatenate(faces), process=False)
        self._owner = np.concatenate(owner)
        self._first_face = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        tri = self._mesh.triangles
        normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        self._normals = _unit_rows(normals)
        self._v0 = tri[:, 0]
        self._instance = np.array([o.instance_id for o in self.objects], dtype=np.int32)
        parts = [
            np.full(c, -1, np.int32) if o.part_ids is None else np.asarray(o.part_ids, np.int32)
            for o, c in zip(self.objects, counts, strict=True)
        ]
        self._part = np.concatenate(parts)
        # one albedo row per face of the whole scene; textured objects are filled per render
        self._albedo = np.full((len(self._owner), 3), 0.75)
        for obj, first, count in zip(self.objects, self._first_face, counts, strict=True):
            table = _albedo_table(obj)
            if table is not None:
                self._albedo[first : first + count] = table
        self._textured = [k for k, o in enumerate(self.objects) if o.texture is not None]
        self._ray_cache: dict[tuple, np.ndarray] = {}
        self._intersector = intersector_cls(self._mesh)

    def rays(self, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
        """World-frame origin (3,) and unit directions (H·W, 3) of the camera's pixel rays."""
        K = np.asarray(camera.K, dtype=np.float64)
        key = (K.tobytes(), camera.width, camera.height, float(camera.pixel_offset))
        local = self._ray_cache.get(key)
        if local is None:
            u, v = np.meshgrid(
                np.arange(camera.width, dtype=np.float64) + camera.pixel_offset,
                np.arange(camera.height, dtype=np.float64) + camera.pixel_offset,
            )
            local = np.stack(
                [(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1
            ).reshape(-1, 3)
            local = _unit_rows(local)
            self._ray_cache = {key: local}  # keep one: the image size rarely changes
        pose = np.asarray(camera.cam_to_world, dtype=np.float64)
        return pose[:3, 3].copy(), _rotate(local, pose[:3, :3])

    def render(
        self, camera: Camera, lighting: Lighting | None = None, untextured: bool = False
    ) -> RenderResult:
        """Ray-cast one image.

        Args:
            camera: Intrinsics, image size and pose.
            lighting: Point light and shading weights; defaults to a headlight.
            untextured: Ignore face colours and textures (uniform grey albedo).

        Returns:
            The per-pixel maps (see :class:`RenderResult`).
        """
        lighting = lighting or Lighting()
        H, W = camera.height, camera.width
        origin, dirs = self.rays(camera)
        n_rays = len(dirs)
        index_tri, index_ray = self._first_hits(origin, dirs)

        # exact float64 hit: intersect the ray with the hit triangle's plane
        n = self._normals[index_tri]
        d = dirs[index_ray]
        denom = np.einsum("ij,ij->i", n, d)
        t = np.einsum("ij,ij->i", n, self._v0[index_tri] - origin) / denom
        points = origin + t[:, None] * d
        facing = n * -np.sign(denom)[:, None]  # double-sided: normal towards the camera

        world_to_cam = camera.world_to_cam
        pts_cam = _rotate(points, world_to_cam[:3, :3]) + world_to_cam[:3, 3]

        obj_idx = self._owner[index_tri]
        depth = np.zeros(n_rays)
        depth[index_ray] = pts_cam[:, 2]
        instance = np.zeros(n_rays, np.int32)
        instance[index_ray] = self._instance[obj_idx]
        part = np.full(n_rays, -1, np.int32)
        part[index_ray] = self._part[index_tri]
        cos_inc = np.zeros(n_rays)
        cos_inc[index_ray] = np.abs(denom)

        albedo = self._albedo_of_hits(index_tri, points, untextured)
        light = origin if lighting.position is None else np.asarray(lighting.position, float)
        to_light = light - points
        to_light = _unit_rows(to_light)
        lambert = np.clip(np.einsum("ij,ij->i", facing, to_light), 0.0, None)
        half = to_light - d
        half = _unit_rows(half)
        spec = np.clip(np.einsum("ij,ij->i", facing, half), 0.0, None) ** lighting.shininess
        shaded = albedo * (lighting.ambient + lighting.diffuse * lambert)[:, None]
        shaded += (lighting.specular * spec * (lambert > 0))[:, None]
        rgb = np.broadcast_to(self.background, (n_rays, 3)).copy()
        rgb[index_ray] = shaded
        rgb8 = np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)

        return RenderResult(
            rgb=rgb8.reshape(H, W, 3),
            depth=depth.reshape(H, W),
            instance=instance.reshape(H, W),
            part=part.reshape(H, W),
            cos_incidence=cos_inc.reshape(H, W),
            pixel_index=index_ray,
            hit_object=obj_idx,
            hit_face=index_tri - self._first_face[obj_idx],
            hit_points_world=points,
            hit_points_camera=pts_cam,
            hit_normals_world=facing,
        )

    def _first_hits(self, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        origins = np.broadcast_to(origin, dirs.shape)
        index_tri, index_ray = self._intersector.intersects_id(
            origins, dirs, multiple_hits=False, return_locations=False
        )
        index_tri, index_ray = np.asarray(index_tri, np.int64), np.asarray(index_ray, np.int64)
        if np.any(np.diff(index_ray) < 0):  # keep hits in pixel order
            order = np.argsort(index_ray, kind="stable")
            index_tri, index_ray = index_tri[order], index_ray[order]
        return index_tri, index_ray

    def _albedo_of_hits(
        self, index_tri: np.ndarray, points: np.ndarray, untextured: bool
    ) -> np.ndarray:
        if untextured:
            return np.full((len(index_tri), 3), 0.75)
        albedo = self._albedo[index_tri]
        if self._textured:
            obj_idx = self._owner[index_tri]
            for k in self._textured:
                sel = np.flatnonzero(obj_idx == k)
                if len(sel) == 0:
                    continue
                obj = self.objects[k]
                texture = obj.texture
                if texture is None:  # _textured lists only objects with a texture
                    continue
                inv = np.linalg.inv(np.asarray(obj.pose, dtype=np.float64))
                local = _rotate(points[sel], inv[:3, :3]) + inv[:3, 3]
                faces = index_tri[sel] - self._first_face[k]
                albedo[sel] = np.asarray(texture(local, faces), dtype=np.float64)
        return albedo


def render(
    objects: Sequence[RenderObject],
    camera: Camera,
    lighting: Lighting | None = None,
    untextured: bool = False,
    background: tuple[int, int, int] = (255, 255, 255),
) -> RenderResult:
    """Render ``objects`` once (builds a :class:`RayCaster`; reuse one for many views).

    Args:
        objects: Meshes with poses, colours / textures, part and instance ids.
        camera: Intrinsics, image size and OpenCV camera-to-world pose.
        lighting: Point light and shading weights; defaults to a headlight.
        untextured: Ignore face colours and textures.
        background: RGB (0..255) where no ray hits.

    Returns:
        The per-pixel maps (see :class:`RenderResult`).
    """
    return RayCaster(objects, background=background).render(camera, lighting, untextured)


def cube_corner_cameras(
    distance: float, width: int, height: int, fov_degrees: float, pixel_offset: float = 0.5
) -> list[Camera]:
    """The 8 cube-corner cameras of the semantic-prototype renders (paper §3.2).

    Centres C_m = distance · σ_m / √3 for σ_m ∈ {-1, 1}³, each looking at the origin with world
    up +y.

    Args:
        distance: Distance ρ of every camera from the origin.
        width: Image width.
        height: Image height.
        fov_degrees: Horizontal field of view.
        pixel_offset: Sub-pixel sample position (0.5 = pixel centres,
        docs/reference-behaviour.md#rendering).

    Returns:
        Eight cameras.
    """
    K = intrinsics_from_fov(width, height, fov_degrees)
    cams = []
    for sigma in np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, -1).T:
        eye = distance * sigma / np.sqrt(3.0)
        cams.append(Camera(K, width, height, look_at(eye, (0.0, 0.0, 0.0)), pixel_offset))
    return cams
