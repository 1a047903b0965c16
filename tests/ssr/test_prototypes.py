"""Semantic prototypes (paper §3.2, eq. 9): coverage, kNN, correspondence, I/O."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from gce.config.stage_configs import PrototypesConfig
from gce.data.synthcat.shapes import CATEGORIES, build_instance, global_part_id
from gce.errors import DataError, UserError
from gce.models.encoders.demo import RandomViTDemo, SynthCatPartsOracle
from gce.ssr.prototypes import (
    InstanceMesh,
    aggregate_knn,
    build_prototypes,
    instance_features,
    lift_features,
    load_prototypes,
    render_views,
    save_prototypes,
    write_visualisations,
)
from gce.ssr.stage1_artifact import InstanceCode, Stage1Artifact

SMALL = PrototypesConfig(image_size=56, knn=8)


def synth_mesh(category: str, index: int = 0) -> tuple[InstanceMesh, np.ndarray]:
    """A SynthCat instance normalised to unit diagonal, and its local part id per face."""
    shape = build_instance(category, index, seed=0)
    diagonal = float(np.linalg.norm(shape.extents))
    mesh = trimesh.Trimesh(shape.mesh.vertices / diagonal, shape.mesh.faces, process=False)
    local = shape.part_ids.astype(np.int32)
    parts = np.asarray(global_part_id(category, local), dtype=np.int32)
    category_id = CATEGORIES.index(category)
    return InstanceMesh(shape.name, category_id, mesh, 1.0, parts), local


def oracle() -> SynthCatPartsOracle:
    # a 4-pixel patch gives a 14 x 14 token grid at 56 px: sharp enough to resolve the parts
    return SynthCatPartsOracle(SynthCatPartsOracle.Config(patch_size=4, dim=32))


def part_tokens(encoder: SynthCatPartsOracle, part_ids: list[int], token: str) -> torch.Tensor:
    """The oracle's token of an image made of one part only, per part: (P, C)."""
    images = torch.tensor(part_ids, dtype=torch.float32).view(-1, 1, 1, 1).expand(-1, 1, 8, 8)
    return encoder(images, token).mean(dim=(2, 3))


def well_inside_parts(
    mesh: trimesh.Trimesh, local: np.ndarray, count: int, margin: float
) -> tuple[np.ndarray, np.ndarray]:
    """Surface samples with their part, keeping those ``margin`` away from any other part."""
    points, faces = trimesh.sample.sample_surface(mesh, count, seed=1)
    labels = local[faces]
    distance = np.full((len(points), int(local.max()) + 1), np.inf)
    for part in np.unique(local):
        sub = mesh.submesh([np.flatnonzero(local == part)], append=True)
        distance[:, part] = trimesh.proximity.closest_point(sub, points)[1]
    other = distance.copy()
    other[np.arange(len(points)), labels] = np.inf
    keep = other.min(axis=1) > margin
    return points[keep], labels[keep]


def stage1_of(meshes: list[InstanceMesh], prototype: np.ndarray) -> Stage1Artifact:
    """A stage-1 artifact whose every instance reconstructs to ``prototype`` (codes 0, s 1)."""
    K, num_points = len(CATEGORIES), len(prototype)
    prototypes = torch.zeros(K, num_points, 3)
    for m in meshes:
        prototypes[m.category] = torch.as_tensor(prototype, dtype=torch.float32)
    return Stage1Artifact(
        category_names=list(CATEGORIES),
        prototypes=prototypes,
        basis=torch.zeros(K, 1, num_points, 3),
        instances=[InstanceCode(m.model_id, m.category, [0.0], [1.0] * 3, 0.0) for m in meshes],
    )


def test_corner_cameras_cover_the_object_and_hits_lie_on_it() -> None:
    instance, _ = synth_mesh("cup")
    views = render_views(instance, SMALL)
    assert len(views) == 8 and all(len(v.pixel_index) > 100 for v in views)
    points, features = lift_features(views, oracle(), "key")
    assert features.shape == (len(points), 32)
    # exact hits: every lifted point lies on the surface
    _, gap, _ = trimesh.proximity.closest_point(instance.mesh, points[::25])
    assert gap.max() < 1e-6
    # coverage: every surface point (inside of the cup included) has lifted points nearby
    surface, _ = trimesh.sample.sample_surface(instance.mesh, 600, seed=2)
    _, distances = aggregate_knn(points, features, surface, 1)
    assert distances.max() < 0.08  # a few 56-px pixel footprints (~0.02 each)


def test_knn_aggregation_reproduces_region_labels_and_ignores_order() -> None:
    rng = np.random.default_rng(0)
    centres = np.array([[0.3, 0.0, 0.0], [-0.3, 0.0, 0.0], [0.0, 0.3, 0.0]])
    labels = np.repeat(np.arange(3), 300)
    points = centres[labels] + rng.normal(scale=0.05, size=(900, 3))
    features = torch.nn.functional.one_hot(torch.from_numpy(labels), 3).float()
    queries = centres + rng.normal(scale=0.02, size=(3, 3))
    aggregated, distances = aggregate_knn(points, features, queries, 50)
    assert torch.equal(aggregated, torch.eye(3))  # constant region features come back exactly
    assert distances.shape == (3, 50) and np.all(np.diff(distances, axis=1) >= 0)
    order = rng.permutation(len(points))
    permuted, _ = aggregate_knn(points[order], features[order], queries, 50)
    assert torch.allclose(permuted, aggregated)
    with pytest.raises(DataError, match="knn"):
        aggregate_knn(points[:10], features[:10], queries, 50)


def test_prototype_rows_near_a_part_carry_that_parts_embedding() -> None:
    """Correspondence with the SynthCat oracle: row i of c_sem describes prototype point i."""
    meshes = [synth_mesh("teapot", 0), synth_mesh("teapot", 1)]
    mesh, local = meshes[0]
    prototype, labels = well_inside_parts(mesh.mesh, local, 400, margin=0.04)
    assert len(np.unique(labels)) >= 3 and len(prototype) > 150
    encoder = oracle()
    stage1 = stage1_of([m for m, _ in meshes], prototype)
    built = build_prototypes(stage1, lambda mid, c: meshes[int(mid[-1])][0], encoder, "key", SMALL)
    k = CATEGORIES.index("teapot")
    assert built.instance_counts[k] == 2 and built.trained.sum() == 1
    c_sem = built.c_sem[k]
    table = part_tokens(encoder, [global_part_id("teapot", p) for p in range(4)], "key")
    predicted = torch.nn.functional.cosine_similarity(c_sem[:, None], table[None], dim=-1).argmax(
        dim=1
    )
    recall = [(predicted.numpy()[labels == p] == p).mean() for p in np.unique(labels)]
    # every part (thin spout included) is recovered, and far above chance (1/4) on average
    assert min(recall) > 0.5 and np.mean(recall) > 0.85
    # the rows follow the prototype points: permuting the points permutes c_sem identically
    order = np.random.default_rng(0).permutation(len(prototype))
    permuted = build_prototypes(
        stage1_of([meshes[0][0]], prototype[order]),
        lambda mid, c: meshes[0][0],
        encoder,
        "key",
        SMALL,
    )
    single = build_prototypes(
        stage1_of([meshes[0][0]], prototype), lambda mid, c: meshes[0][0], encoder, "key", SMALL
    )
    assert torch.allclose(permuted.c_sem[k], single.c_sem[k][order], atol=1e-5)


def test_key_and_value_tokens_give_different_features() -> None:
    instance, _ = synth_mesh("bottle")
    encoder = RandomViTDemo(RandomViTDemo.Config(embed_dim=24, depth=1, num_heads=2))
    queries, _ = trimesh.sample.sample_surface(instance.mesh, 64, seed=0)
    key, _ = instance_features(instance, queries, encoder, "key", SMALL)
    value, _ = instance_features(instance, queries, encoder, "value", SMALL)
    assert key.shape == value.shape == (64, 24)
    assert not torch.allclose(key, value, atol=1e-3)


def test_bad_settings_and_missing_inputs_are_user_errors() -> None:
    instance, _ = synth_mesh("box")
    with pytest.raises(UserError, match="patch size"):
        lift_features(
            render_views(instance, dataclasses.replace(SMALL, image_size=50)),
            oracle().__class__(SynthCatPartsOracle.Config()),
            "key",
        )
    with pytest.raises(UserError, match="camera_distance"):
        render_views(instance, dataclasses.replace(SMALL, camera_distance=0.4))
    no_parts = dataclasses.replace(instance, part_ids=None)
    with pytest.raises(DataError, match="part"):
        lift_features(render_views(no_parts, SMALL), oracle(), "key")
    with pytest.raises(DataError, match=r"parts\.npy"):
        render_views(no_parts, dataclasses.replace(SMALL, albedo="parts"))


def test_artifact_round_trip_visualisation_and_untrained_categories(tmp_path: Path) -> None:
    meshes = [synth_mesh("box")[0]]
    prototype, _ = trimesh.sample.sample_surface(meshes[0].mesh, 48, seed=0)
    built = build_prototypes(
        stage1_of(meshes, prototype),
        lambda mid, c: meshes[0],
        oracle(),
        "value",
        SMALL,
        encoder_name="synthcat_parts",
        stage1_hash="abc",
    )
    save_prototypes(tmp_path, built)
    loaded = load_prototypes(tmp_path)
    assert torch.equal(loaded.c_sem, built.c_sem) and loaded.c_sem.shape == (10, 48, 32)
    assert loaded.token_type == "value" and loaded.encoder == "synthcat_parts"
    assert loaded.trained_categories() == [0] and loaded.instance_counts[0] == 1
    assert torch.allclose(loaded.points[0], torch.as_tensor(prototype, dtype=torch.float32))
    header = json.loads((tmp_path / "prototypes.json").read_text())
    assert header["pretrained"] is False and header["feature_dim"] == 32
    assert header["instance_counts"]["box"] == 1 and header["stage1_hash"] == "abc"
    assert loaded.semantic(torch.tensor([0, 0])).shape == (2, 48, 32)
    with pytest.raises(DataError, match="bottle"):
        loaded.semantic(torch.tensor([1]))
    files = write_visualisations(loaded, tmp_path / "viz")
    assert [f.name for f in files] == ["box.ply", "box.png"]
    cloud = trimesh.load(files[0])
    assert len(cloud.vertices) == 48 and len(np.unique(cloud.colors[:, :3], axis=0)) > 5
    (tmp_path / "prototypes.json").write_text(json.dumps({**header, "version": 99}))
    with pytest.raises(UserError, match="version"):
        load_prototypes(tmp_path)


def test_untextured_renders_are_grey_and_part_albedo_is_a_switch() -> None:
    instance, _ = synth_mesh("cup")
    (grey, *_) = render_views(instance, SMALL)
    hit = grey.depth > 0
    rgb = grey.rgb[hit].astype(int)
    assert np.all(rgb[:, 0] == rgb[:, 1]) and np.all(rgb[:, 1] == rgb[:, 2])  # no texture
    assert np.all(grey.rgb[~hit] == 255)  # white background
    (coloured, *_) = render_views(instance, dataclasses.replace(SMALL, albedo="parts"))
    assert np.ptp(coloured.rgb[hit].astype(int), axis=1).max() > 30  # parts get hues


def test_metric_stage1_frame_is_brought_into_the_render_frame() -> None:
    """A ``metric`` stage-1 reconstruction is divided by the diagonal before the kNN."""
    instance, _ = synth_mesh("box")
    queries, _ = trimesh.sample.sample_surface(instance.mesh, 32, seed=0)
    nocs, _ = instance_features(instance, queries, oracle(), "key", SMALL)
    metric = dataclasses.replace(instance, frame_scale=0.3)
    scaled, _ = instance_features(metric, queries * 0.3, oracle(), "key", SMALL)
    assert torch.allclose(nocs, scaled, atol=1e-6)
