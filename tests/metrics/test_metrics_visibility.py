"""The breakdown of the protocol's metrics by GT visible fraction (gce.metrics.visibility)."""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from gce import cli
from gce.errors import UserError
from gce.metrics.evaluate import evaluate_results
from gce.metrics.results_io import EvaluationWarning, write_results
from gce.metrics.synthetic import make_results
from gce.metrics.visibility import bin_labels, bin_of, check_edges

SIZE = np.array([0.5, 0.6, 0.62])


def _rt(x: float, z: float = 1.0, s: float = 0.2) -> np.ndarray:
    RT = np.eye(4)
    RT[:3, :3] *= s
    RT[:3, 3] = [x, 0.0, z]
    return RT


def _evaluate(results, iou="legacy", **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", EvaluationWarning)
        return evaluate_results(results, "nocs", iou, check_ties=False, **kwargs)


def _with_visibility(results: list[dict], seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    return [{**r, "gt_visib_fract": rng.random(len(r["gt_class_ids"]))} for r in results]


def test_bins_are_half_open_except_the_last() -> None:
    edges = (0.0, 0.3, 0.6, 1.0)
    assert bin_of(np.array([0.0, 0.29, 0.3, 0.6, 0.99, 1.0]), edges).tolist() == [0, 0, 1, 2, 2, 2]
    assert bin_labels(edges) == ["[0, 0.3)", "[0.3, 0.6)", "[0.6, 1]"]
    with pytest.raises(UserError, match="increasing"):
        check_edges([0.5, 0.2])


def test_one_bin_over_everything_is_the_unbinned_table_bit_for_bit() -> None:
    results = _with_visibility(make_results(3, "nocs", 60), 0)
    result = _evaluate(results, visibility_bins=(0.0, 1.0))
    vis = result.visibility
    assert vis.absent is None
    has_gt = vis.num_gt[0] > 0
    assert has_gt.all()  # every class is present in this set
    np.testing.assert_array_equal(vis.iou_ap[0], result.iou_ap)
    np.testing.assert_array_equal(vis.pose_ap[0], result.pose_ap)


def test_bins_partition_the_gt_and_leave_the_unbinned_table_unchanged() -> None:
    results = _with_visibility(make_results(4, "nocs", 60), 1)
    plain = _evaluate(results)
    binned = _evaluate(results, visibility_bins=(0.0, 0.3, 0.6, 1.0))
    np.testing.assert_array_equal(plain.iou_ap, binned.iou_ap)
    np.testing.assert_array_equal(plain.pose_ap, binned.pose_ap)
    total = sum(int(np.count_nonzero(r["gt_class_ids"] > 0)) for r in results)
    assert binned.visibility.num_gt.sum() == total
    assert plain.to_json() == {k: v for k, v in binned.to_json().items() if k != "by_visibility"}


def _image(gts, preds) -> dict:
    """gts: (x, visib); preds: (x, score); all class 1 (bottle), identical box sizes."""
    return {
        "gt_class_ids": np.ones(len(gts), dtype=np.int32),
        "gt_RTs": np.array([_rt(x) for x, _ in gts]).reshape(-1, 4, 4),
        "gt_scales": np.tile(SIZE, (len(gts), 1)),
        "gt_visib_fract": np.array([v for _, v in gts], dtype=float),
        "pred_class_ids": np.ones(len(preds), dtype=np.int32),
        "pred_RTs": np.array([_rt(x) for x, _ in preds]).reshape(-1, 4, 4),
        "pred_scales": np.tile(SIZE, (len(preds), 1)),
        "pred_scores": np.array([s for _, s in preds], dtype=float),
    }


def test_unmatched_predictions_go_to_the_bin_of_the_gt_they_overlap_most() -> None:
    # GT A (visible 0.9) at x=-0.5, GT B (visible 0.1) at x=+0.5. p1 is exact on A; p2 is a
    # poor box of B (shifted: IoU between 0.25 and 0.5); p3 overlaps nothing.
    image = _image(
        gts=[(-0.5, 0.9), (0.5, 0.1)],
        preds=[(-0.5, 0.80), (0.5 + 0.03, 0.97), (0.0, 0.95)],
    )
    result = _evaluate(  # true extents: the legacy IoU's axis-0 boxes overlap far too much
        [image], iou="corrected", visibility_bins=(0.0, 0.5, 1.0), iou_thresholds=(0.25, 0.9)
    )
    vis = result.visibility
    bottle = result.classes.index("bottle")
    iou25, iou90 = 0, 1
    assert vis.num_gt[:, bottle].tolist() == [1, 1]
    # low bin at IoU 0.25: p2 (TP of B) and p3 (FP everywhere) rank p2 0.97, p3 0.95
    assert vis.iou_ap[0, bottle, iou25] == pytest.approx(1.0)
    # high bin at IoU 0.25: p3 FP first, then p1 TP; p2 is B's and ignored here
    assert vis.iou_ap[1, bottle, iou25] == pytest.approx(0.5)
    # IoU 0.9: p2 no longer matches B but is charged to B's bin (not an FP of the high bin)
    assert vis.iou_ap[0, bottle, iou90] == 0.0
    assert vis.iou_ap[1, bottle, iou90] == pytest.approx(0.5)
    # counted as an FP in every bin instead, p2 (0.97) would drop the high bin to 1/3


def test_empty_bins_are_nan_and_excluded_from_nothing_else() -> None:
    image = _image(gts=[(-0.5, 0.9)], preds=[(-0.5, 0.8)])
    result = _evaluate([image], visibility_bins=(0.0, 0.3, 0.6, 1.0))
    vis = result.visibility
    assert vis.num_gt.sum(axis=1).tolist() == [0, 0, 1]
    assert np.isnan(vis.iou_ap[0]).all() and np.isnan(vis.iou_ap[1]).all()
    assert vis.iou_ap[2, -1].tolist() == [1.0] * vis.iou_ap.shape[-1]  # mean over bottle only
    document = json.loads(json.dumps(result.to_json(), allow_nan=False))
    first = document["by_visibility"]["metrics"][0]
    assert first["bin"] == "[0, 0.3)" and first["num_gt"] == 0
    assert first["metrics"]["IoU50"]["mean"] is None


def test_results_without_visibility_still_evaluate_and_say_the_data_is_absent() -> None:
    results = make_results(5, "nocs", 20)  # no gt_visib_fract: older or other methods' files
    mixed = _with_visibility(results[:10], 2) + results[10:]
    for case in (results, mixed):
        result = _evaluate(case, visibility_bins=(0.0, 0.3, 0.6, 1.0))
        assert "no visibility data" in result.visibility.absent
        assert result.binned_metrics() is None
        np.testing.assert_array_equal(result.iou_ap, _evaluate(case).iou_ap)
        assert "absent" in result.to_json()["by_visibility"]


def test_a_visible_fraction_outside_0_1_is_a_clear_error() -> None:
    image = _image(gts=[(-0.5, 0.9)], preds=[])
    image["gt_visib_fract"] = np.array([1.5])
    with pytest.raises(UserError, match="gt_visib_fract"):
        _evaluate([image])


def test_gce_evaluate_by_visibility(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    results = _with_visibility(make_results(6, "nocs", 30), 3)
    write_results(tmp_path / "results", [(f"scene/{k:04d}", r) for k, r in enumerate(results)])
    out = tmp_path / "tables"
    code = cli.main(
        ["evaluate", str(tmp_path / "results"), "--protocol", "nocs", "--by", "visibility",
         "--out", str(out)]
    )  # fmt: skip
    assert code == 0
    printed = capsys.readouterr().out
    assert "by GT visible fraction" in printed and "[0.6, 1]" in printed
    document = json.loads((out / "metrics.json").read_text())
    assert [b["bin"] for b in document["by_visibility"]["metrics"]] == [
        "[0, 0.3)",
        "[0.3, 0.6)",
        "[0.6, 1]",
    ]
    rows = (out / "metrics_by_visibility.csv").read_text().splitlines()
    assert rows[0].startswith("protocol,iou,visible,class,num_gt,IoU25")
    assert "| visible | GT |" in (out / "metrics.md").read_text()
    assert not math.isnan(document["by_visibility"]["metrics"][2]["metrics"]["IoU25"]["mean"])


def test_gce_evaluate_without_visibility_data_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    write_results(
        tmp_path / "r", [(f"{k:04d}", r) for k, r in enumerate(make_results(7, "nocs", 5))]
    )
    code = cli.main(["evaluate", str(tmp_path / "r"), "--protocol", "nocs", "--by", "visibility"])
    assert code == 0
    assert "no visibility data" in capsys.readouterr().out
    assert cli.main(["evaluate", str(tmp_path / "r"), "--protocol", "nocs",
                     "--visibility-bins", "0,1"]) == 2  # fmt: skip
