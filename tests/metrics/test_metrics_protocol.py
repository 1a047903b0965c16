"""Hand-computed cases of the protocol (docs/reference-behaviour.md#evaluation)."""

import json
import math
import warnings

import numpy as np
import pytest

from gce.metrics import matching
from gce.metrics.ap import average_precision
from gce.metrics.evaluate import evaluate_results
from gce.metrics.protocols import PROTOCOLS, get_protocol
from gce.metrics.results_io import EvaluationWarning

NOCS = ("bottle", "bowl", "camera", "can", "laptop", "mug")


def _rt(t, yaw_deg=0.0, s=0.2):
    a = np.deg2rad(yaw_deg)
    RT = np.eye(4)
    RT[:3, :3] = s * np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    RT[:3, 3] = t
    return RT


def _image(gts=(), preds=()):
    """gts: (class_id, RT, size, hv); preds: (class_id, RT, size, score)."""
    return {
        "gt_class_ids": np.array([g[0] for g in gts], dtype=np.int32),
        "gt_RTs": np.array([g[1] for g in gts]).reshape(-1, 4, 4),
        "gt_scales": np.array([g[2] for g in gts], dtype=float).reshape(-1, 3),
        "gt_handle_visibility": np.array([g[3] for g in gts], dtype=np.int64),
        "pred_class_ids": np.array([p[0] for p in preds], dtype=np.int64),
        "pred_RTs": np.array([p[1] for p in preds]).reshape(-1, 4, 4),
        "pred_scales": np.array([p[2] for p in preds], dtype=float).reshape(-1, 3),
        "pred_scores": np.array([p[3] for p in preds], dtype=float),
        "pred_bboxes": np.ones((len(preds), 4), dtype=np.int32),
    }


SIZE = np.array([0.5, 0.6, 0.62])


def _evaluate(results, protocol="nocs", iou="legacy", **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", EvaluationWarning)
        return evaluate_results(results, protocol, iou, **kwargs)


def test_ap_check_value_uses_float32_recall():
    ap = average_precision(np.array([[True, False, True]]), np.array([0.9, 0.8, 0.7]), 3)
    assert ap[0] == 0.5555555721124013
    assert ap[0] != 5 / 9


def test_ap_edge_cases():
    assert average_precision(np.zeros((1, 0), bool), np.zeros(0), 0)[0] == 0.0
    assert average_precision(np.zeros((1, 0), bool), np.zeros(0), 4)[0] == 0.0
    assert math.isnan(average_precision(np.zeros((1, 2), bool), np.ones(2), 0)[0])


def test_tp_fp_tp_image_and_the_iou_prefilter_for_pose():
    cam = NOCS.index("camera") + 1
    gts = [(cam, _rt([x, 0.0, 1.0]), SIZE, 1) for x in (-0.3, 0.0, 0.3)]
    preds = [
        (cam, _rt([-0.3, 0.0, 1.0]), SIZE, 0.9),  # TP
        (cam, _rt([0.0, 0.5, 3.0]), SIZE, 0.8),  # FP, far from everything
        (cam, _rt([0.0, 0.0, 1.0]), SIZE, 0.7),  # TP
        (0, _rt([0.3, 0.0, 1.0]), SIZE, 0.95),  # background class id: ignored
    ]
    result = _evaluate([_image(gts, preds)])
    row = NOCS.index("camera")
    np.testing.assert_array_equal(result.iou_ap[row], 0.5555555721124013)
    # pose APs only see the IoU-0.1 matched pairs: the FP and the missed GT are dropped
    np.testing.assert_array_equal(result.pose_ap[row], 1.0)
    # the mean is over the 6 classes (absent classes count 0), background excluded
    assert result.iou_ap[-1, 0] == np.mean([0, 0, 0.5555555721124013, 0, 0, 0])
    assert result.degrees == (5.0, 10.0, 360.0)
    assert result.shifts_cm == (2.0, 5.0, 100.0)


@pytest.mark.parametrize(("visibility", "expected"), [(0, 1.0), (1, 0.0)])
def test_mug_handle_visibility_makes_the_rotation_error_symmetric(visibility, expected):
    mug = NOCS.index("mug") + 1
    square = np.array([0.5, 0.6, 0.5])  # x = z: the box is unchanged by a 90 deg y rotation
    gts = [(mug, _rt([0.0, 0.0, 1.0]), square, visibility)]
    preds = [(mug, _rt([0.0, 0.0, 1.0], yaw_deg=90), square, 0.9)]
    result = _evaluate([_image(gts, preds)])
    row = NOCS.index("mug")
    assert result.ap_row("IoU50")[row] == 1.0
    assert result.ap_row("5deg2cm")[row] == expected
    assert result.pose_ap[row, -1, -1] == 1.0  # 360 deg / 100 cm


def test_housecat_ignores_handle_visibility_and_treats_glass_as_symmetric():
    protocol = get_protocol("housecat6d")
    cup = protocol.classes.index("cup") + 1
    glass = protocol.classes.index("glass") + 1
    square = np.array([0.5, 0.6, 0.5])
    gts = [(cup, _rt([0.0, 0.0, 1.0]), square, 0), (glass, _rt([0.3, 0.0, 1.0]), square, 1)]
    preds = [
        (cup, _rt([0.0, 0.0, 1.0], yaw_deg=90), square, 0.9),
        (glass, _rt([0.3, 0.0, 1.0], yaw_deg=90), square, 0.8),
    ]
    result = _evaluate([_image(gts, preds)], "housecat6d")
    assert result.ap_row("5deg2cm")[cup - 1] == 0.0
    assert result.ap_row("5deg2cm")[glass - 1] == 1.0


def test_iou_is_strict_and_pose_thresholds_are_inclusive():
    block = matching.Block(
        image=0,
        class_id=1,
        gt_index=np.array([0]),
        pred_index=np.array([0]),
        scores=np.array([0.5]),
        iou={"legacy": np.array([[0.25]], dtype=np.float32)},
        iou_scan={"legacy": np.array([[0]])},
        errors=np.array([[[5.0, 2.0]]]),
    )
    (m,) = matching.match_blocks(
        [block], 1, "legacy", [0.1, 0.25], [(5.0, 2.0), (4.999, 2.0), (5.0, 1.999)]
    )
    np.testing.assert_array_equal(m.iou_tp[:, 0], [True, False])
    np.testing.assert_array_equal(m.pose_tp[:, 0], [True, False, False])


def test_nan_pose_errors_are_never_a_hit_unlike_the_reference():
    """The reference skips a pair when ``error > threshold``, so NaN passed; gce tests ``<=``."""
    block = matching.Block(
        image=0,
        class_id=1,
        gt_index=np.array([0]),
        pred_index=np.array([0]),
        scores=np.array([0.5]),
        iou={"legacy": np.array([[0.9]], dtype=np.float32)},
        iou_scan={"legacy": np.array([[0]])},
        errors=np.array([[[np.nan, 1.0]]]),
    )
    (m,) = matching.match_blocks([block], 1, "legacy", [0.1], [(5.0, 2.0)])
    assert m.iou_tp[0, 0] and not m.pose_tp[0, 0]


def test_predictions_without_gt_give_nan_and_json_null():
    cam, laptop = NOCS.index("camera") + 1, NOCS.index("laptop") + 1
    image = _image(
        [(cam, _rt([0.0, 0.0, 1.0]), SIZE, 1)],
        [(cam, _rt([0.0, 0.0, 1.0]), SIZE, 0.9), (laptop, _rt([0.3, 0.0, 1.0]), SIZE, 0.5)],
    )
    result = _evaluate([image])
    assert math.isnan(result.iou_ap[NOCS.index("laptop"), 0])
    assert math.isnan(result.iou_ap[-1, 0])
    document = json.loads(json.dumps(result.to_json(), allow_nan=False))
    assert document["metrics"]["IoU25"]["mean"] is None
    assert document["metrics"]["IoU25"]["per_class"]["camera"] == 100.0
    assert document["ap"]["iou"][NOCS.index("laptop")][0] is None


def test_ties_keep_the_reference_order_and_report_the_alternatives():
    cam = NOCS.index("camera") + 1
    gts = [(cam, _rt([0.0, 0.0, 1.0]), SIZE, 1)]
    preds = [
        (cam, _rt([0.0, 0.0, 1.0]), SIZE, 1.0),  # accurate, first in input order
        (cam, _rt([0.0, 0.0, 1.0], yaw_deg=20), SIZE, 1.0),  # 20 deg off, last
    ]
    with pytest.warns(EvaluationWarning, match="2 predictions share their score"):
        result = evaluate_results([_image(gts, preds)], "nocs", "legacy")
    # numpy's argsort of equal scores is the identity, reversed: the last prediction goes first
    assert result.ap_row("5deg2cm")[NOCS.index("camera")] == 0.0
    ref, first, last = result.ties.metrics["5deg2cm"]
    assert (ref, last) == (0.0, 0.0)
    assert first == pytest.approx(100 / 6)
    assert result.ties.spread("5deg2cm") == pytest.approx(100 / 6)


def test_protocol_tables():
    nocs, housecat = PROTOCOLS["nocs"], PROTOCOLS["housecat6d"]
    assert nocs.classes == NOCS
    assert nocs.symmetric == {"bottle", "bowl", "can"} and nocs.handle_class == "mug"
    assert (nocs.degrees, nocs.shifts_cm) == ((5, 10), (2, 5))
    assert nocs.iou_thresholds == (0.10, 0.25, 0.50, 0.75)
    assert housecat.classes[:4] == ("box", "bottle", "can", "cup") and len(housecat.classes) == 10
    assert housecat.symmetric == {"bottle", "can", "glass"} and housecat.handle_class is None
    assert housecat.shifts_cm == (2, 5, 10)
    assert housecat.iou_variants == ("legacy", "corrected")


def test_headline_columns_follow_the_grid():
    result = _evaluate([_image()], "housecat6d")
    assert result.metric_names(headline=True) == [
        "IoU25",
        "IoU50",
        "IoU75",
        "5deg2cm",
        "5deg5cm",
        "10deg2cm",
        "10deg5cm",
        "10deg10cm",
    ]
    nocs = _evaluate([_image()], "nocs")
    assert "10deg10cm" not in nocs.metric_names(headline=True)
    custom = _evaluate([_image()], "nocs", degrees=[15], shifts_cm=[3])
    assert custom.metric_names(headline=True)[-1] == "15deg3cm"
