"""Tests of gce.render.raycast: exact ray geometry, maps, cameras, shading modes, embree check."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from gce.render import raycast as render
from gce.render.raycast import Camera, Lighting, RayCaster, RenderObject, look_at

K = np.array([[100.0, 0.0, 39.5], [0.0, 100.0, 29.5], [0.0, 0.0, 1.0]])


def _box_scene() -> tuple[list[RenderObject], Camera]:
    box = trimesh.creation.box((0.2, 0.2, 0.2))
    pose_a = np.eye(4)
    pose_a[:3, 3] = [-0.12, 0.0, 0.0]
    pose_b = trimesh.transformations.rotation_matrix(0.6, [0, 1, 0])
    pose_b[:3, 3] = [0.15, 0.02, 0.1]
    colors = np.tile([[255, 0, 0]], (len(box.faces), 1)).astype(np.uint8)
    parts = np.arange(len(box.faces)) // 2
    objects = [
        RenderObject(box, pose_a, face_colors=colors, part_ids=parts, instance_id=3),
        RenderObject(box, pose_b, instance_id=7),
    ]
    camera = Camera(K, 80, 60, look_at((0.1, 0.5, 1.0), (0.0, 0.0, 0.0)))
    return objects, camera


def test_hits_are_exact_and_match_pinhole_back_projection() -> None:
    objects, camera = _box_scene()
    result = RayCaster(objects).render(camera)
    assert result.hit.sum() > 500
    v, u = np.nonzero(result.hit)
    z = result.depth[v, u]
    # HouseCat6D back-projection: x = (u - cx) z / fx with no half-pixel offset
    back = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], 1)
    np.testing.assert_allclose(back, result.points_camera[v, u], atol=1e-9)
    # every hit lies on the surface of the box it belongs to
    for k, obj in enumerate(objects):
        sel = result.object_index[v, u] == k
        local = (result.points_world[v, u][sel] - obj.pose[:3, 3]) @ obj.pose[:3, :3]
        np.testing.assert_allclose(np.abs(local).max(axis=1), 0.1, atol=1e-9)
    cam = result.points_world[v, u] @ camera.world_to_cam[:3, :3].T + camera.world_to_cam[:3, 3]
    np.testing.assert_allclose(cam, result.points_camera[v, u], atol=1e-12)


def test_id_maps_agree_with_the_objects() -> None:
    objects, camera = _box_scene()
    result = render.render(objects, camera)
    hit = result.hit
    assert set(np.unique(result.instance[hit])) == {3, 7}
    assert np.all(result.instance[~hit] == 0)
    assert np.all(result.depth[~hit] == 0)
    first = result.object_index == 0
    np.testing.assert_array_equal(result.part[first], objects[0].part_ids[result.face_index[first]])
    assert np.all(result.part[result.object_index == 1] == -1)
    assert np.all(result.rgb[~hit] == 255)  # white background by default


def test_face_colours_textures_and_untextured_mode() -> None:
    objects, camera = _box_scene()
    caster = RayCaster(objects)
    lighting = Lighting(ambient=1.0, diffuse=0.0, specular=0.0)
    shaded = caster.render(camera, lighting)
    red = shaded.object_index == 0
    assert np.all(shaded.rgb[red] == [255, 0, 0])
    plain = caster.render(camera, lighting, untextured=True)
    assert np.all(plain.rgb[plain.hit] == round(0.75 * 255))

    def stripes(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
        return np.where((points[:, :1] > 0), [0.0, 1.0, 0.0], [0.0, 0.0, 1.0])

    objects[1].texture = stripes
    textured = RayCaster(objects).render(camera, lighting)
    second = textured.rgb[textured.object_index == 1]
    assert {tuple(c) for c in second} == {(0, 255, 0), (0, 0, 255)}


def test_lambertian_shading_follows_the_light() -> None:
    plane = trimesh.creation.box((2.0, 0.01, 2.0))
    camera = Camera(K, 80, 60, look_at((0.0, 1.0, 0.01), (0.0, 0.0, 0.0)))
    caster = RayCaster([RenderObject(plane, face_colors=np.full((12, 3), 200, np.uint8))])
    overhead = caster.render(camera, Lighting(position=(0.0, 1.0, 0.0), specular=0.0))
    grazing = caster.render(camera, Lighting(position=(5.0, 0.1, 0.0), specular=0.0))
    assert overhead.rgb.mean() > grazing.rgb.mean() + 10


def test_look_at_and_cube_corner_cameras() -> None:
    eye, target = np.array([0.3, 0.4, -0.5]), np.array([0.05, 0.0, 0.1])
    pose = look_at(eye, target)
    R = pose[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    target_cam = np.linalg.inv(pose) @ np.r_[target, 1.0]
    assert target_cam[0] == pytest.approx(0.0, abs=1e-12)
    assert target_cam[1] == pytest.approx(0.0, abs=1e-12)
    assert target_cam[2] > 0
    assert (R[:, 1] @ [0, 1, 0]) < 0  # camera y (down) points against world up
    cams = render.cube_corner_cameras(1.5, 64, 64, 50.0)
    assert len(cams) == 8
    centres = np.array([c.cam_to_world[:3, 3] for c in cams])
    np.testing.assert_allclose(np.linalg.norm(centres, axis=1), 1.5)
    assert len({tuple(np.sign(c)) for c in centres}) == 8
    for cam in cams:
        origin = cam.world_to_cam @ [0, 0, 0, 1]
        assert abs(origin[0]) < 1e-9 and abs(origin[1]) < 1e-9 and origin[2] > 0


def test_cube_corner_render_of_a_sphere_sees_it_from_every_side() -> None:
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.4)
    caster = RayCaster([RenderObject(sphere)])
    for cam in render.cube_corner_cameras(1.5, 32, 32, 50.0):
        result = caster.render(cam, untextured=True)
        assert result.hit[16, 16]
        # the central ray hits the sphere 1.1 m from the camera (polygonal: within 1 cm)
        assert result.depth[16, 16] == pytest.approx(1.1, abs=0.01)


def test_missing_embree_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(trimesh.ray, "has_embree", False)
    objects, _ = _box_scene()
    with pytest.raises(render.RendererUnavailableError, match="embreex"):
        RayCaster(objects)
