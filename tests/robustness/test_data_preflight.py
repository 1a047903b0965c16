"""Data problems found before they cost a training run: ``gce data check --deep`` reads every
frame as training does, ``gce fit`` reads the first frame of every scene of the splits it will
read before the first stage trains, and an evaluation split left empty names the dataset.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from gce.cli import main
from gce.config.recipe import load_recipe
from gce.data.frame_check import preflight
from gce.data.housecat6d import HouseCat6D
from gce.errors import DataError
from helpers.tiny_recipes import TINY_POSE


@pytest.fixture
def root(synthcat_root: Path, tmp_path: Path) -> Path:
    copy = tmp_path / "synthcat"
    shutil.copytree(synthcat_root, copy)
    return copy


def _recipe(tmp: Path, root: Path) -> Path:
    path = tmp / "tiny.yaml"
    path.write_text(TINY_POSE.format(runs=tmp / "runs", root=root))
    return path


def _to_uint8(path: Path) -> None:
    depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(path), np.clip(depth // 10, 0, 255).astype(np.uint8))


def _blank(path: Path) -> None:
    shape = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).shape[:2]
    cv2.imwrite(str(path), np.zeros(shape, np.uint8))


def test_deep_check_of_a_clean_dataset_is_ok(
    root: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["data", "check", str(root), "--deep"]) == 0
    out = capsys.readouterr().out
    assert "OK: no problems found" in out
    assert "6 train frames read" in out and "3 test frames read" in out


def test_deep_check_reports_every_problem_with_its_file(
    root: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    eight_bit = root / "test_scene1" / "depth" / "000001.png"
    _to_uint8(eight_bit)
    blank = root / "val_scene1" / "instance" / "000002.png"
    _blank(blank)
    small = root / "scene01" / "depth" / "000000.png"
    cv2.imwrite(str(small), np.full((60, 80), 500, np.uint16))
    zero = root / "scene02" / "depth" / "000001.png"
    cv2.imwrite(str(zero), np.zeros((120, 160), np.uint16))
    far = root / "scene02" / "depth" / "000002.png"
    cv2.imwrite(str(far), np.full((120, 160), 60_000, np.uint16))
    assert main(["data", "check", str(root), "--deep", "--examples", "10"]) == 1
    out = capsys.readouterr().out
    assert f"{eight_bit}: " in out and "uint8" in out
    assert (
        f"{blank}: none of the label ids" in out and "labelled objects without mask pixels" in out
    )
    assert "scene01/000000: the depth image is (60, 80) but the colour image is (120, 160)" in out
    assert f"{zero}: no pixel has a depth measurement" in out
    assert f"{far}: up to 60.0 m" in out


def test_deep_check_reads_only_the_splits_asked_for(
    root: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _blank(root / "test_scene1" / "instance" / "000001.png")  # only reading the pixels shows it
    assert main(["data", "check", str(root), "--deep", "--split", "train"]) == 0
    assert "test frames read" not in capsys.readouterr().out


def test_deep_check_finds_nocs_test_frames_without_segmentation_results(
    nocs: tuple[Path, dict], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A missing results pickle silently dropped its frame from the test."""
    root = tmp_path / "nocs"
    shutil.copytree(nocs[0], root)
    argv = ["data", "check", str(root), "--format", "nocs", "--deep"]
    assert main(argv) == 0
    assert "OK: no problems found" in capsys.readouterr().out
    (root / "segmentation_results" / "REAL275" / "results_test_scene_1_0001.pkl").unlink()
    assert main(argv) == 1
    out = capsys.readouterr().out
    assert "test frame without segmentation_results" in out
    assert f"{root / 'real' / 'test' / 'scene_1' / '0001'}: left out of the test" in out


def test_8bit_depth_in_the_test_scenes_stops_fit_before_anything_trains(
    root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Before: found when the test split was read, after the whole training run."""
    for path in (root / "test_scene1" / "depth").glob("*.png"):
        _to_uint8(path)
    recipe = _recipe(tmp_path, root)
    assert main(["fit", str(recipe)]) == 2
    err = capsys.readouterr().err
    depth = root / "test_scene1" / "depth" / "000000.png"
    assert f"[test] test_scene1/000000: {depth}: unsupported depth image (uint8" in err
    assert f"gce data check {root} --deep" in err and "Traceback" not in err
    assert not (tmp_path / "runs" / "tiny").exists()  # no run directory: nothing trained


def test_preflight_reads_one_frame_per_scene_and_respects_skip_bad(root: Path) -> None:
    reader = HouseCat6D(root)
    _to_uint8(root / "test_scene1" / "depth" / "000001.png")  # not a scene's first frame
    preflight(reader, ["train", "val", "test"])
    _to_uint8(root / "scene01" / "depth" / "000000.png")  # scene01's first frame
    with pytest.raises(DataError, match=r"\[train\] scene01/000000"):
        preflight(reader, ["train"])
    preflight(reader, ["train"], skip_bad=True)  # scene02 is fine: scene01 would be skipped
    _to_uint8(root / "scene02" / "depth" / "000000.png")
    with pytest.raises(DataError, match="scene02/000000"):
        preflight(reader, ["train"], skip_bad=True)


def test_an_empty_test_split_names_the_dataset_not_a_temporary_folder(
    root: Path, tmp_path: Path
) -> None:
    """Before: "…/artifacts/pose/.tmp-<hash>-<pid>/results: no such file or folder"."""
    for path in (root / "test_scene1" / "instance").glob("*.png"):
        _blank(path)
    loaded = load_recipe(_recipe(tmp_path, root))
    datamodule = loaded.recipe.data.build(loaded.registry)
    with pytest.raises(DataError) as caught:
        datamodule.setup("test")
    message = str(caught.value)
    assert message.startswith(f"{root}: the test split has no object to evaluate")
    assert "data.min_test_pixels=16" in message and f"gce data check {root} --deep" in message
    assert ".tmp-" not in message
