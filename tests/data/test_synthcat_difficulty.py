"""SynthCat difficulty: visible fractions, occluders, truncation, transparent depth, presets."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from gce import safe_pickle
from gce.config.components.difficulty import PRESETS, Difficulty, resolve_difficulty
from gce.data import synthcat
from gce.data.housecat6d import HouseCat6D
from gce.data.synthcat import scenes
from gce.data.synthcat.shapes import build_instance
from gce.errors import UserError
from gce.render.raycast import Camera, look_at

SMALL = dict(
    scenes=1,
    frames_per_scene=3,
    instances_per_category=2,
    heldout_per_category=1,
    seed=5,
    size=(160, 120),
    val_scenes=0,
    test_scenes=1,
    categories=("box", "glass", "cup"),
    objects_per_scene=(3, 3),
)


def _one_object_scene() -> tuple[scenes.SceneLayout, np.ndarray, np.ndarray]:
    shape = build_instance("box", 0, 0)
    layout = scenes.sample_layout([shape], np.random.default_rng(0))
    K = scenes.default_intrinsics(160, 120)
    target = layout.objects[0].obj_to_world[:3, 3]
    pose = look_at(target + np.array([0.0, 0.35, 0.45]), target)
    return layout, K, pose


def test_an_unoccluded_object_in_view_is_fully_visible() -> None:
    layout, K, pose = _one_object_scene()
    render = scenes.build_caster(layout).render(Camera(K, 160, 120, pose))
    assert (render.instance == 1).sum() > 200
    visib = scenes.visible_fractions(
        layout, scenes.silhouette_casters(layout), pose, render.instance, K
    )
    assert visib.dtype == np.float32
    np.testing.assert_allclose(visib, [1.0], atol=1e-6)


def test_visible_fraction_is_visible_pixels_over_the_unoccluded_silhouette() -> None:
    layout, K, pose = _one_object_scene()
    instance = scenes.build_caster(layout).render(Camera(K, 160, 120, pose)).instance.copy()
    full = int((instance == 1).sum())
    rows = np.flatnonzero((instance == 1).any(1))
    instance[: rows[len(rows) // 2]] = 0  # an occluder hides the upper half of the mask
    visib = scenes.visible_fractions(layout, scenes.silhouette_casters(layout), pose, instance, K)
    assert visib[0] == pytest.approx((instance == 1).sum() / full, abs=1e-6)
    assert 0.2 < visib[0] < 0.8


def test_truncation_counts_the_part_outside_the_image_as_not_visible() -> None:
    layout, K, pose = _one_object_scene()
    always = Difficulty(truncation=1.0, truncation_cut=(0.4, 0.4))
    panned = scenes.truncate_view(layout, pose, K, (160, 120), always, np.random.default_rng(1))
    assert not np.allclose(panned, pose)
    instance = scenes.build_caster(layout).render(Camera(K, 160, 120, panned)).instance
    cols = np.flatnonzero((instance == 1).any(0))
    assert cols[0] == 0 or cols[-1] == 159  # the object touches the border
    visib = scenes.visible_fractions(layout, scenes.silhouette_casters(layout), panned, instance, K)
    assert 0.4 < visib[0] < 0.8  # ~40 % of its projected width is outside


def test_occluders_stand_between_the_camera_and_lower_the_visible_fraction() -> None:
    layout, K, pose = _one_object_scene()
    heavy = Difficulty(occluders=(3, 3), occluder_height=(0.8, 0.8), occluder_width=(1.0, 1.0))
    occluders = scenes.place_occluders(layout, pose, heavy, np.random.default_rng(2))
    assert occluders and all(o.instance_id == 0 for o in occluders)
    caster = scenes.build_caster(layout, occluders)
    instance = caster.render(Camera(K, 160, 120, pose)).instance
    visib = scenes.visible_fractions(layout, scenes.silhouette_casters(layout), pose, instance, K)
    assert visib[0] < 0.6


def test_clean_preset_draws_nothing_extra_and_matches_the_default_generator(
    tmp_path: Path,
) -> None:
    synthcat.generate(tmp_path / "default", **SMALL)
    synthcat.generate(tmp_path / "clean", **SMALL, difficulty="clean")
    for a in sorted((tmp_path / "default").rglob("*.png")):
        b = tmp_path / "clean" / a.relative_to(tmp_path / "default")
        assert a.read_bytes() == b.read_bytes()


@pytest.fixture(scope="module")
def hard(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("hard")
    difficulty = {"preset": "hard", "transparent_depth_missing": 1.0}
    synthcat.generate(root, **SMALL, difficulty=difficulty)
    return root


def test_labels_record_visible_fractions_and_the_manifest_the_difficulty(hard: Path) -> None:
    manifest = json.loads((hard / "synthcat.json").read_text())
    recorded = manifest["config"]["difficulty"]
    assert recorded["preset"] == "hard" and recorded["transparent_depth_missing"] == 1.0
    assert recorded["occluders"] == list(PRESETS["hard"].occluders)
    fractions = []
    for path in sorted(hard.glob("*/labels/*_label.pkl")):
        label = safe_pickle.load(path)
        visib = label["visib_fract"]
        assert visib.dtype == np.float32 and visib.shape == (len(label["instance_ids"]),)
        assert np.all((visib >= 0) & (visib <= 1))
        fractions.extend(visib.tolist())
    assert min(fractions) < 0.9  # hard frames hold partially visible objects


def test_transparent_categories_lose_their_depth(hard: Path) -> None:
    glass_pixels = 0
    for scene in sorted(p for p in hard.iterdir() if p.is_dir() and "scene" in p.name):
        meta = [line.split() for line in (scene / "meta.txt").read_text().splitlines()]
        glass = [int(i) for i, _, name in meta if name.startswith("glass")]
        for depth_path in sorted((scene / "depth").glob("*.png")):
            depth = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)
            inst = cv2.imread(str(scene / "instance" / depth_path.name))[:, :, 2]
            mask = np.isin(inst, glass)
            glass_pixels += int(mask.sum())
            assert not depth[mask].any()  # probability 1: no depth on glass
            assert depth[inst > 0][~mask[inst > 0]].any()  # other objects keep theirs
    assert glass_pixels > 0


def test_the_housecat6d_reader_carries_visib_fract(hard: Path) -> None:
    reader = HouseCat6D(hard)
    record = reader.load_labels(reader.frames("test")[0])
    label = safe_pickle.load(reader.label_path(record))
    assert [g.visib_fract for g in record.gt] == pytest.approx(label["visib_fract"].tolist())


def test_presets_and_overrides_resolve_and_bad_ones_are_named() -> None:
    assert resolve_difficulty(None) == PRESETS["clean"]
    moderate = resolve_difficulty({"preset": "moderate", "occluders": [0, 1]})
    assert moderate.occluders == (0, 1) and moderate.truncation == PRESETS["moderate"].truncation
    with pytest.raises(UserError, match="preset 'brutal' is unknown"):
        resolve_difficulty("brutal")
    with pytest.raises(UserError, match="unknown field"):
        resolve_difficulty({"preset": "hard", "fog": 1})
    with pytest.raises(UserError, match=r"truncation = 1\.5"):
        synthcat.generate(Path("unused"), **SMALL, difficulty={"truncation": 1.5})
    with pytest.raises(UserError, match="transparent categories"):
        Difficulty(transparent=("window",)).validate(("box", "glass"))
