"""Tests of SynthCat: procedural models, HouseCat6D layout, labels, determinism, `gce data synth`.

Tolerances: with exact depth (``depth_noise=False``) every back-projected pixel lies within
1 mm of its GT-posed model (uint16 mm quantisation moves a point at most 0.5 mm·|d|/d_z along
its ray); with sensor noise the median is within 1.5 mm.
"""

from __future__ import annotations

import argparse
import json
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from gce import safe_pickle
from gce.commands import synthcat as command
from gce.data import synthcat
from gce.data.synthcat.shapes import (
    CATEGORIES,
    PART_COLORS,
    PART_NAMES,
    SYMMETRIC_CATEGORIES,
    build_instance,
    global_part_id,
)
from gce.errors import UserError

SMALL = dict(
    scenes=1,
    frames_per_scene=2,
    instances_per_category=2,
    heldout_per_category=1,
    seed=3,
    size=(160, 120),
    val_scenes=1,
    test_scenes=1,
    categories=("bottle", "cup", "remote"),
    objects_per_scene=(3, 4),
)


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("synth") / "clean"
    synthcat.generate(root, **{**SMALL, "depth_noise": False}, workers=0)
    return root


@pytest.fixture(scope="module")
def noisy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("synth") / "noisy"
    synthcat.generate(root, **SMALL, workers=0)
    return root


def _frames(root: Path) -> list[tuple[Path, str]]:
    return [
        (scene, rgb.stem)
        for scene in sorted(p for p in root.iterdir() if p.is_dir() and "scene" in p.name)
        for rgb in sorted((scene / "rgb").glob("*.png"))
    ]


def _meta(scene: Path) -> list[tuple[int, int, str]]:
    return [
        (int(a), int(b), c)
        for a, b, c in (line.split() for line in (scene / "meta.txt").read_text().split("\n"))
    ]


def _surface_distance(
    root: Path, scene: Path, stem: str, instance_id: int
) -> tuple[np.ndarray, np.ndarray]:
    """Distances of the instance's back-projected depth pixels to its GT-posed model."""
    K = np.loadtxt(scene / "intrinsics.txt").reshape(3, 3)
    depth = cv2.imread(str(scene / "depth" / f"{stem}.png"), cv2.IMREAD_UNCHANGED) / 1000.0
    mask = cv2.imread(str(scene / "instance" / f"{stem}.png"))[:, :, 2] == instance_id
    label = safe_pickle.load(scene / "labels" / f"{stem}_label.pkl")
    k = label["instance_ids"].index(instance_id)
    v, u = np.nonzero(mask & (depth > 0))
    z = depth[v, u]
    pts = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], 1)
    R, t = label["rotations"][k].astype(np.float64), label["translations"][k].astype(np.float64)
    local = (pts - t) @ R  # R^T (p - t), row-wise
    name = label["model_list"][k]
    mesh = trimesh.load(root / "obj_models_small_size_final" / name.split("-")[0] / f"{name}.obj")
    _, dist, face = trimesh.proximity.closest_point(mesh, local)
    return dist, face


# ----------------------------------------------------------------------------- shapes


@pytest.mark.parametrize("category", CATEGORIES)
def test_every_category_builds_a_closed_centred_metric_model(category: str) -> None:
    shapes = [build_instance(category, i, seed=0) for i in range(3)]
    for shape in shapes:
        mesh = shape.mesh
        assert mesh.is_watertight, shape.name
        assert shape.name.count("-") == 1 and shape.name.startswith(category + "-")
        # HouseCat6D: extents = 2 * max vertex coordinate = box extents (centred on the box)
        np.testing.assert_allclose(shape.extents, mesh.extents, atol=1e-9)
        np.testing.assert_allclose(mesh.bounds.mean(axis=0), 0.0, atol=1e-9)
        assert np.all(shape.extents > 0.005) and np.all(shape.extents < 0.4), shape.extents
        assert len(shape.part_ids) == len(mesh.faces) and len(shape.face_colors) == len(mesh.faces)
        assert set(np.unique(shape.part_ids)) == set(range(len(PART_NAMES[category])))
        # category-consistent part colours: each part within the jitter of its base colour
        base = np.asarray(PART_COLORS[category], dtype=float)[shape.part_ids]
        assert np.all(np.abs(shape.face_colors - base) <= 0.2 * base + 1)
    # instances share structure but differ in proportions
    assert len({tuple(np.round(s.extents, 4)) for s in shapes}) == 3


def test_instances_are_deterministic_and_independent_of_each_other() -> None:
    a, b = build_instance("teapot", 2, seed=5), build_instance("teapot", 2, seed=5)
    np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
    np.testing.assert_array_equal(a.face_colors, b.face_colors)
    c = build_instance("teapot", 2, seed=6)
    assert not np.allclose(a.extents, c.extents)


def _rotated_surface_error(category: str, degrees: float) -> float:
    mesh = build_instance(category, 1, seed=0).mesh
    points = mesh.sample(1500, seed=0)
    rot = trimesh.transformations.rotation_matrix(np.radians(degrees), [0, 1, 0])[:3, :3]
    _, dist, _ = trimesh.proximity.closest_point(mesh, points @ rot.T)
    return float(dist.max())


@pytest.mark.parametrize("category", sorted(SYMMETRIC_CATEGORIES))
def test_symmetric_categories_are_invariant_under_rotation_about_y(category: str) -> None:
    for degrees in (37.0, 90.0, 211.0):
        assert _rotated_surface_error(category, degrees) < 5e-4, (category, degrees)


@pytest.mark.parametrize("category", ["cup", "teapot", "shoe", "box"])
def test_asymmetric_categories_are_not(category: str) -> None:
    assert _rotated_surface_error(category, 37.0) > 5e-3


# ----------------------------------------------------------------------------- layout


def test_housecat6d_layout_and_label_types(clean: Path) -> None:
    names = sorted(p.name for p in clean.iterdir())
    assert names == [
        "obj_models_small_size_final",
        "scene01",
        "synthcat.json",
        "test_scene1",
        "val_scene1",
    ]
    for scene in (clean / "scene01", clean / "val_scene1", clean / "test_scene1"):
        text = (scene / "meta.txt").read_text()
        assert not text.endswith("\n")  # a final newline is a phantom object for AG-Pose
        meta = _meta(scene)
        assert [m[0] for m in meta] == list(range(1, len(meta) + 1))
        K = np.loadtxt(scene / "intrinsics.txt")
        assert K.shape == (3, 3) and K[2, 2] == 1.0
        for _, class_id, name in meta:
            category = name.split("-")[0]
            assert CATEGORIES[class_id - 1] == category
            assert (clean / "obj_models_small_size_final" / category / f"{name}.obj").is_file()
            assert (scene / "obj_pose_final" / f"{name}.txt").is_file()
        for stem in ("000000", "000001"):
            rgb = cv2.imread(str(scene / "rgb" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
            depth = cv2.imread(str(scene / "depth" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
            inst = cv2.imread(str(scene / "instance" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
            parts = cv2.imread(str(scene / "parts" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
            assert rgb.shape == (120, 160, 3) and rgb.dtype == np.uint8
            assert depth.shape == (120, 160) and depth.dtype == np.uint16
            assert 300 < np.median(depth[depth > 0]) < 2500  # millimetres
            assert inst.shape == (120, 160, 3) and not inst[:, :, :2].any()
            assert parts.shape == (120, 160) and parts.dtype == np.uint8
            label = safe_pickle.load(scene / "labels" / f"{stem}_label.pkl")
            n = len(meta)
            assert label["instance_ids"] == [m[0] for m in meta]
            assert label["class_ids"] == [m[1] for m in meta]
            assert label["model_list"] == [m[2] for m in meta]
            assert label["bboxes"].shape == (n, 4) and label["bboxes"].dtype == np.int32
            assert label["rotations"].shape == (n, 3, 3)
            assert label["translations"].shape == (n, 3) and label["gt_scales"].shape == (n, 3)
            np.testing.assert_allclose(np.linalg.det(label["rotations"]), 1.0, atol=1e-5)


def test_gt_scales_are_the_models_extents(clean: Path) -> None:
    label = safe_pickle.load(clean / "scene01" / "labels" / "000000_label.pkl")
    for name, size in zip(label["model_list"], label["gt_scales"], strict=True):
        stem = clean / "obj_models_small_size_final" / name.split("-")[0] / name
        mesh = trimesh.load(stem.with_suffix(".obj"))
        np.testing.assert_allclose(2 * np.abs(mesh.vertices).max(axis=0), size, atol=1e-6)
        # the loaded OBJ keeps the face order, so parts.npy row f is face f's part
        original = build_instance(name.split("-")[0], int(name[-3:]), SMALL["seed"])
        np.testing.assert_allclose(mesh.triangles, original.mesh.triangles, atol=1e-7)
        np.testing.assert_array_equal(np.load(stem.with_suffix(".parts.npy")), original.part_ids)


def test_heldout_instances_never_appear_outside_test_scenes(clean: Path) -> None:
    manifest = json.loads((clean / "synthcat.json").read_text())
    heldout, train = set(manifest["heldout_instances"]), set(manifest["train_instances"])
    assert heldout and train and not heldout & train
    for scene in clean.iterdir():
        if not scene.is_dir() or "scene" not in scene.name:
            continue
        models = {m[2] for m in _meta(scene)}
        if scene.name.startswith("test_scene"):
            assert models <= heldout
        else:
            assert models <= train, scene.name
        for stem in ("000000", "000001"):
            label = safe_pickle.load(scene / "labels" / f"{stem}_label.pkl")
            assert set(label["model_list"]) == models


def test_instance_map_and_bboxes_match_the_labels(clean: Path) -> None:
    visible = 0
    for scene, stem in _frames(clean):
        inst = cv2.imread(str(scene / "instance" / f"{stem}.png"))[:, :, 2]
        label = safe_pickle.load(scene / "labels" / f"{stem}_label.pkl")
        assert set(np.unique(inst)) - {0} <= set(label["instance_ids"])
        for iid, box in zip(label["instance_ids"], label["bboxes"], strict=True):
            rows, cols = np.nonzero(inst == iid)
            if len(rows) == 0:
                continue
            visible += 1
            assert list(box) == [rows.min(), cols.min(), rows.max() + 1, cols.max() + 1]
    assert visible >= 10


def test_back_projected_depth_lies_on_the_gt_posed_model(clean: Path, noisy: Path) -> None:
    checked = 0
    for scene, stem in _frames(clean)[::2]:
        for iid, _, _ in _meta(scene):
            dist, _ = _surface_distance(clean, scene, stem, iid)
            if len(dist) < 20:
                continue
            checked += 1
            assert dist.max() < 1e-3, (scene.name, stem, iid, dist.max())
    assert checked >= 4
    for scene, stem in _frames(noisy)[:2]:
        for iid, _, _ in _meta(scene):
            dist, _ = _surface_distance(noisy, scene, stem, iid)
            if len(dist) >= 20:
                assert np.median(dist) < 1.5e-3


def test_parts_map_agrees_with_the_per_face_part_ids(clean: Path) -> None:
    scene, stem = _frames(clean)[0]
    parts_map = cv2.imread(str(scene / "parts" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
    inst = cv2.imread(str(scene / "instance" / f"{stem}.png"))[:, :, 2]
    assert not parts_map[inst == 0].any()
    agree = total = 0
    depth = cv2.imread(str(scene / "depth" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
    for iid, _, name in _meta(scene):
        category = name.split("-")[0]
        face_parts = np.load(clean / "obj_models_small_size_final" / category / f"{name}.parts.npy")
        mask = (inst == iid) & (depth > 0)
        if mask.sum() < 20:
            continue
        ids = parts_map[mask]
        valid = set(global_part_id(category, np.arange(len(PART_NAMES[category]))).tolist())
        assert set(np.unique(ids)) <= valid
        _, face = _surface_distance(clean, scene, stem, iid)
        expected = global_part_id(category, face_parts[face].astype(int))
        agree += int((expected == ids).sum())
        total += len(ids)
    # nearest-face look-ups can pick a neighbouring part right at a part boundary
    assert total > 100 and agree / total > 0.97


def test_output_is_byte_identical_for_any_worker_count(clean: Path, tmp_path: Path) -> None:
    for workers in (1, 2):
        root = tmp_path / f"w{workers}"
        synthcat.generate(root, **{**SMALL, "depth_noise": False}, workers=workers)
        files = sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())
        assert files == sorted(p.relative_to(clean) for p in clean.rglob("*") if p.is_file())
        for rel in files:
            assert (root / rel).read_bytes() == (clean / rel).read_bytes(), rel


def test_existing_data_is_never_lost_silently(clean: Path, tmp_path: Path) -> None:
    again = synthcat.generate(clean, **{**SMALL, "depth_noise": False})
    assert again.skipped
    with pytest.raises(UserError, match="--force"):
        synthcat.generate(clean, **{**SMALL, "seed": 4, "depth_noise": False})
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(UserError, match="not a SynthCat dataset"):
        synthcat.generate(foreign, **{**SMALL, "frames_per_scene": 1})
    tiny = {
        **SMALL,
        "frames_per_scene": 1,
        "val_scenes": 0,
        "test_scenes": 0,
        "categories": ("can",),
    }
    synthcat.generate(foreign, **tiny, force=True)
    assert (foreign / "notes.txt").read_text() == "keep me"  # only generator-owned entries go
    assert (foreign / "scene01" / "rgb" / "000000.png").is_file()


def test_labels_are_plain_pickles_the_restricted_unpickler_accepts(clean: Path) -> None:
    path = clean / "scene01" / "labels" / "000000_label.pkl"
    assert safe_pickle.load(path).keys() == pickle.loads(path.read_bytes()).keys()


# ----------------------------------------------------------------------------- command


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    return parser


def test_gce_data_synth_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cmd"
    args = _parser().parse_args(
        [
            "--out", str(out), "--scenes", "1", "--frames-per-scene", "1",
            "--instances-per-category", "1", "--heldout-per-category", "1", "--seed", "1",
            "--size", "96x64", "--categories", "glass,can", "--no-progress",
        ]
    )  # fmt: skip
    assert command.run(args) == 0
    assert "frames/s" in capsys.readouterr().out
    assert cv2.imread(str(out / "test_scene1" / "rgb" / "000000.png")).shape == (64, 96, 3)
    assert {p.name for p in (out / "obj_models_small_size_final").iterdir()} == {"glass", "can"}
    assert command.run(args) == 0
    assert "nothing to do" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--size", "640by480"], "WxH"),
        (["--categories", "mug"], "unknown"),
        (["--heldout-per-category", "0"], "held-out"),
        (["--objects-per-scene", "4"], "MIN-MAX"),
    ],
)
def test_gce_data_synth_rejects_bad_arguments(
    tmp_path: Path, argv: list[str], message: str
) -> None:
    args = _parser().parse_args(["--out", str(tmp_path / "x"), *argv])
    with pytest.raises(UserError, match=message):
        command.run(args)
    assert not (tmp_path / "x").exists()


def test_validation_only_instances_stay_out_of_train_and_test(tmp_path) -> None:
    import json

    from gce.data.housecat6d import HouseCat6D
    from gce.data.synthcat import generate

    generate(
        tmp_path / "d",
        scenes=1,
        frames_per_scene=1,
        instances_per_category=1,
        heldout_per_category=1,
        val_heldout_per_category=1,
        val_scenes=1,
        test_scenes=1,
        size=(64, 48),
        categories=["box", "cup"],
        objects_per_scene=(2, 2),
    )
    manifest = json.loads((tmp_path / "d" / "synthcat.json").read_text())
    val = set(manifest["val_instances"])
    assert val and not val & set(manifest["train_instances"])
    assert not val & set(manifest["heldout_instances"])
    reader = HouseCat6D(tmp_path / "d")
    trained = {model for model, _ in reader.training_instances()}
    assert not trained & val  # the shape stages never see them
    seen_in_val = {
        label.model_id
        for record in reader.frames("val")
        for label in (reader.load_labels(record).gt or [])
    }
    assert seen_in_val and seen_in_val <= val


def _tiny_recipe_overrides(root: Path) -> list[str]:
    return [
        f"data.root={root}",
        "data.generate.scenes=1",
        "data.generate.frames_per_scene=1",
        "data.generate.instances_per_category=1",
        "data.generate.val_scenes=0",
        "data.generate.val_heldout_per_category=0",
        "data.generate.test_scenes=1",
        "data.generate.width=96",
        "data.generate.height=64",
        "data.generate.categories=[glass,can]",
    ]


def test_gce_data_synth_recipe_writes_what_fit_would_generate(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from gce.cli import main
    from gce.config.recipe import load_recipe
    from gce.data.datamodules import SynthCatDataModule

    root = tmp_path / "synth"
    overrides = _tiny_recipe_overrides(root)
    recipe = str(Path(__file__).resolve().parents[2] / "recipes" / "synthcat.yaml")
    argv = ["data", "synth", "--recipe", recipe, *overrides, "--no-progress"]
    assert main(argv) == 0
    assert "frames/s" in capsys.readouterr().out
    assert cv2.imread(str(root / "test_scene1" / "rgb" / "000000.png")).shape == (64, 96, 3)
    # the fit path (the recipe's own generate step) finds the identical dataset complete
    config = load_recipe(recipe, overrides).recipe.data.config
    summary = SynthCatDataModule.generate(config, progress=False)
    assert summary is not None and summary.skipped


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        # an option given at its default value still conflicts with the recipe's
        (["--recipe", "recipes/synthcat.yaml", "--scenes", "4"], "--scenes with --recipe"),
        (["--recipe", "recipes/synthcat.yaml", "--out", "x"], "--out with --recipe"),
        (["--recipe", "recipes/housecat.yaml"], "no `generate` section"),
        (["--out", "x", "data.generate.scenes=2"], "need --recipe"),
        ([], "needs --out"),
    ],
)
def test_gce_data_synth_recipe_refuses_conflicting_options(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, argv: list[str], message: str
) -> None:
    repo = Path(__file__).resolve().parents[2]
    monkeypatch.chdir(tmp_path)
    argv = [str(repo / a) if a.startswith("recipes/") else a for a in argv]
    with pytest.raises(UserError, match=message):
        command.run(_parser().parse_args(argv))
    assert not (tmp_path / "x").exists() and not (tmp_path / "data").exists()
