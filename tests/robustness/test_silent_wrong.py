"""Silent wrong numbers: input that would give plausible but wrong metrics or poses is caught.

- A singular ``sR`` (GT or prediction) gives a NaN rotation error; the reference evaluator
  counts it as a hit (its test is ``error > threshold``). gce never does, and names the file
  and instance of a degenerate GT.
- A depth image is decoded by its dtype *and* channel count: a 3-channel 16-bit PNG is
  refused (the NOCS loader decodes it as 8-bit encoded depth, off by a factor), by the readers,
  ``gce data check`` and ``gce predict`` alike.
- Instance labels and intrinsics that would pose the wrong thing or put it 10^10 m away are
  refused: label id 0 (the background), an id labelled twice, ``fx`` zero, NaN or implausible.
"""

from __future__ import annotations

import pickle
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from gce.cli import main
from gce.data.records import read_depth_mm
from gce.errors import DataError, UserError
from gce.metrics.evaluate import evaluate_path


def _rt(sR: np.ndarray, t: list[float]) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = sR, t
    return matrix


GOOD = _rt(0.2 * np.eye(3), [0.0, 0.0, 0.6])
SINGULAR = _rt(np.zeros((3, 3)), [0.0, 0.0, 0.6])


def _write_result(path: Path, gt: np.ndarray, pred: np.ndarray) -> Path:
    """One image, one camera (an asymmetric NOCS class) GT and one prediction."""
    result = {
        "gt_class_ids": np.array([3]),
        "gt_RTs": gt[None],
        "gt_scales": np.ones((1, 3)),
        "gt_handle_visibility": np.array([1]),
        "pred_class_ids": np.array([3]),
        "pred_RTs": pred[None],
        "pred_scales": np.ones((1, 3)),
        "pred_scores": np.array([0.9]),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(result))
    return path


@pytest.mark.parametrize(
    ("gt", "pred", "key"),
    [
        pytest.param(GOOD, SINGULAR, "pred_RTs", id="singular prediction"),
        pytest.param(SINGULAR, GOOD, "gt_RTs", id="singular GT"),
    ],
)
def test_nan_rotation_error_is_never_a_hit(
    tmp_path: Path, gt: np.ndarray, pred: np.ndarray, key: str
) -> None:
    file = _write_result(tmp_path / "results" / "scene1_0000.pkl", gt, pred)
    with pytest.warns(UserWarning, match=rf"{file}: key '{key}' has a singular .* index \[0\]"):
        (result,) = evaluate_path(file, "nocs", iou="legacy")
    metrics = result.metrics()
    for name in ("5deg2cm", "5deg5cm", "10deg5cm"):
        assert metrics[name]["per_class"]["camera"] == 0.0, name


def test_valid_poses_score_as_before(tmp_path: Path) -> None:
    """The same file with a valid pose is a hit at every threshold (the fix changes no valid
    number; tests/metrics/test_metrics_crosscheck.py compares with the reference code)."""
    file = _write_result(tmp_path / "r.pkl", GOOD, GOOD)
    (result,) = evaluate_path(file, "nocs", iou="legacy")
    assert result.metrics()["5deg5cm"]["per_class"]["camera"] == 100.0


def test_gce_evaluate_names_the_file_and_instance_of_a_degenerate_gt(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    file = _write_result(tmp_path / "results" / "scene1_0000.pkl", SINGULAR, GOOD)
    assert main(["evaluate", str(tmp_path / "results"), "--protocol", "nocs"]) == 0
    captured = capsys.readouterr()
    err = " ".join(captured.err.split())
    assert f"{file}: key 'gt_RTs' has a singular rotation-scale block" in err
    assert "at index [0]: 1 GT instance(s) whose rotation is undefined" in err
    assert "Fix these GT poses" in err


# ----------------------------------------------------------------------------- depth images
FRAME = ("test_scene1", "000000")


@pytest.fixture
def dataset(tmp_path: Path, synthcat_root: Path) -> Path:
    """A private copy of the tiny SynthCat dataset (HouseCat6D layout) to damage."""
    root = tmp_path / "synthcat"
    shutil.copytree(synthcat_root, root)
    return root


def _frame(root: Path, folder: str) -> Path:
    scene, stem = FRAME
    return root / scene / ("intrinsics.txt" if folder == "intrinsics" else f"{folder}/{stem}.png")


def _three_channel_16_bit(depth_png: Path) -> np.ndarray:
    """Rewrite a millimetre depth PNG as 3 equal 16-bit channels; return the millimetres."""
    depth = cv2.imread(str(depth_png), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and depth.ndim == 2
    cv2.imwrite(str(depth_png), np.repeat(depth[:, :, None], 3, axis=2))
    return depth


def test_depth_is_decoded_by_dtype_and_channels(tmp_path: Path) -> None:
    millimetres = np.array([[577, 0], [1026, 65535]], dtype=np.uint16)
    single = tmp_path / "single.png"
    cv2.imwrite(str(single), millimetres)
    assert np.array_equal(read_depth_mm(single), millimetres)
    nocs = tmp_path / "nocs.png"  # NOCS encoding: 256·G + R in OpenCV channels 1, 2
    encoded = np.stack([np.zeros_like(millimetres), millimetres // 256, millimetres % 256], -1)
    cv2.imwrite(str(nocs), encoded.astype(np.uint8))
    expected = millimetres.copy()
    assert np.array_equal(read_depth_mm(nocs), expected)
    wide = tmp_path / "wide.png"
    cv2.imwrite(str(wide), np.repeat(millimetres[:, :, None], 3, axis=2))
    with pytest.raises(DataError, match=r"wide.png: unsupported depth image \(uint16, 3 chan"):
        read_depth_mm(wide)
    eight = tmp_path / "eight.png"
    cv2.imwrite(str(eight), (millimetres // 256).astype(np.uint8))
    with pytest.raises(DataError, match="uint8, 1 channel"):
        read_depth_mm(eight)


def test_data_check_reports_a_three_channel_16_bit_depth(
    dataset: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    depth = _frame(dataset, "depth")
    _three_channel_16_bit(depth)
    assert main(["data", "check", str(dataset)]) == 1
    out = capsys.readouterr().out
    assert "1  unsupported depth image" in out
    assert f"{depth}: unsupported depth image (uint16, 3 channel(s)); gce reads" in out


def _predict(root: Path, tmp: Path, **changed: str) -> list[str]:
    """`gce predict` of one frame; the model file need not exist (input is checked first)."""
    files = {
        "model": str(tmp / "no-model.pt"),
        "rgb": str(_frame(root, "rgb")),
        "depth": str(_frame(root, "depth")),
        "instances": str(_frame(root, "instance")),
        "labels": "1:box",
        "intrinsics": str(_frame(root, "intrinsics")),
        "out": str(tmp / "out"),
    }
    files.update(changed)
    return ["predict", *[item for key, value in files.items() for item in (f"--{key}", value)]]


def test_predict_refuses_a_three_channel_16_bit_depth(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _three_channel_16_bit(_frame(dataset, "depth"))
    assert main(_predict(dataset, tmp_path)) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "unsupported depth image (uint16, 3 channel(s)" in err and "ambiguous" in err
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------- labels, camera
@pytest.mark.parametrize(
    ("labels", "message"),
    [
        pytest.param("0:box", "labels id 0, which is the background", id="background id"),
        pytest.param("1:box,1:cup", "id 1 is labelled twice ('box' and 'cup')", id="duplicate"),
    ],
)
def test_predict_refuses_labels_that_pose_the_wrong_thing(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], labels: str, message: str
) -> None:
    assert main(_predict(dataset, tmp_path, labels=labels)) == 2
    assert message in " ".join(capsys.readouterr().err.split())


def test_the_python_api_refuses_the_background_id_too() -> None:
    from gce.delivery.predict import masks_to_stack

    with pytest.raises(UserError, match="id 0 is the background"):
        masks_to_stack(np.ones((4, 4), dtype=np.int64), {0: "box"}, (4, 4))


@pytest.mark.parametrize(
    ("values", "message"),
    [
        pytest.param("1e-9 0 80 0 1e-9 60 0 0 1", "field of view", id="fx 1e-9"),
        pytest.param("0 0 80 0 500 60 0 0 1", "fx must be finite", id="fx 0"),
        pytest.param("nan 0 80 0 500 60 0 0 1", "fx must be finite", id="fx nan"),
    ],
)
def test_predict_refuses_impossible_intrinsics(
    dataset: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    values: str,
    message: str,
) -> None:
    intrinsics = tmp_path / "K.txt"
    intrinsics.write_text(values)
    assert main(_predict(dataset, tmp_path, intrinsics=str(intrinsics))) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert f"{intrinsics}" in err and message in err


@pytest.mark.parametrize("fx", ["0", "nan"])
def test_readers_refuse_impossible_intrinsics(
    dataset: Path, capsys: pytest.CaptureFixture[str], fx: str
) -> None:
    """fx = 0 or NaN in intrinsics.txt: reported by `gce data check`, not a NaN loss later."""
    path = _frame(dataset, "intrinsics")
    rows = path.read_text().split("\n")
    first = rows[0].split()
    rows[0] = " ".join([fx, *first[1:]])
    path.write_text("\n".join(rows))
    assert main(["data", "check", str(dataset)]) == 1
    out = " ".join(capsys.readouterr().out.split())
    assert "bad or missing intrinsics.txt" in out and "impossible camera intrinsics" in out
    from gce.data.housecat6d import read_intrinsics

    with pytest.raises(DataError, match="fx must be finite, and fx, fy positive"):
        read_intrinsics(path)


@pytest.mark.parametrize(
    ("depth_scale", "metres_file", "message"),
    [
        pytest.param("0", False, "the depth scale must be a positive number", id="scale 0"),
        pytest.param("-1000", False, "the depth scale must be a positive number", id="negative"),
        pytest.param("1000", True, "it looks like millimetres", id="float depth in mm"),
    ],
)
def test_predict_refuses_depth_units_it_would_misread(
    dataset: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    depth_scale: str,
    metres_file: bool,
    message: str,
) -> None:
    depth = str(_frame(dataset, "depth"))
    if metres_file:  # millimetres saved as float: read as metres they would be 600 m away
        depth = str(tmp_path / "depth.npy")
        millimetres = cv2.imread(str(_frame(dataset, "depth")), cv2.IMREAD_UNCHANGED)
        np.save(depth, millimetres.astype(np.float32))
    argv = _predict(dataset, tmp_path, depth=depth, **{"depth-scale": depth_scale})
    assert main(argv) == 2
    assert message in " ".join(capsys.readouterr().err.split())
