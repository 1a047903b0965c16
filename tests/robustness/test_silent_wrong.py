"""Silent wrong numbers: input that would give plausible but wrong metrics or poses is caught.

- A singular ``sR`` (GT or prediction) gives a NaN rotation error; the reference evaluator
  counts it as a hit (its test is ``error > threshold``). gce never does, and names the file
  and instance of a degenerate GT.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

from gce.cli import main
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
