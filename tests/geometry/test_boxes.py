import numpy as np
import pytest

from gce.geometry import boxes


def _rt(t, R=None, s=1.0):
    RT = np.eye(4)
    RT[:3, :3] = s * (np.eye(3) if R is None else R)
    RT[:3, 3] = t
    return RT


def _ry(deg):
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def test_box_corners_follow_the_nocs_order_and_extents():
    corners = boxes.box_corners(np.array([2.0, 4.0, 6.0]))
    assert corners.shape == (8, 3)
    np.testing.assert_array_equal(corners[0], [1, 2, 3])
    np.testing.assert_array_equal(corners[1], [1, 2, -3])
    np.testing.assert_array_equal(corners[2], [-1, 2, 3])
    np.testing.assert_array_equal(corners[7], [-1, -2, -3])
    np.testing.assert_array_equal(corners.max(0) - corners.min(0), [2, 4, 6])
    assert boxes.box_corners(np.ones(3, dtype=np.float32)).dtype == np.float32


def test_transform_points_applies_scale_rotation_translation():
    RT = _rt([1.0, 2.0, 3.0], _ry(90), s=2.0)
    out = boxes.transform_points(RT, np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]))
    np.testing.assert_allclose(out, [[1.0, 2.0, 1.0], [1.0, 2.0, 3.0]], atol=1e-12)


def test_legacy_iou_reproduces_the_axis0_quirk_and_corrected_is_true_iou():
    size = np.full(3, 0.3)
    gt = _rt([0.3, -0.2, 2.0])
    pred = _rt([0.35, -0.2, 2.0])  # shifted 5 cm in x
    assert boxes.box_iou_3d(pred, size, gt, size, "legacy") == pytest.approx(1.0)
    assert boxes.box_iou_3d(pred, size, gt, size, "corrected") == pytest.approx(0.25 / 0.35)


def test_corrected_iou_basic_cases():
    size = np.ones(3)
    assert boxes.box_iou_3d(_rt([0, 0, 0]), size, _rt([0, 0, 0]), size, "corrected") == 1.0
    assert boxes.box_iou_3d(_rt([0, 0, 0]), size, _rt([2, 0, 0]), size, "corrected") == 0.0
    half = boxes.box_iou_3d(_rt([0.5, 0, 0]), size, _rt([0, 0, 0]), size, "corrected")
    assert half == pytest.approx(1 / 3)


def test_symmetric_search_recovers_a_rotation_about_y():
    size = np.array([0.2, 0.5, 0.8])
    gt = _rt([0.1, 0.0, 1.0], s=0.5)
    pred = _rt([0.1, 0.0, 1.0], _ry(-36), s=0.5)  # 36 deg = 2 of the 20 steps
    plain = boxes.box_iou_3d(pred, size, gt, size, "corrected")
    searched = boxes.box_iou_3d(pred, size, gt, size, "corrected", symmetric=True)
    assert plain < 0.9
    assert searched == pytest.approx(1.0, abs=1e-9)


def test_y_rotations_start_at_identity():
    mats = boxes.y_rotations()
    assert mats.shape == (20, 4, 4)
    np.testing.assert_array_equal(mats[0], np.eye(4))


def test_unknown_variant_is_rejected():
    with pytest.raises(ValueError, match="variant"):
        boxes.extents(np.zeros((1, 3, 8)), "axis1")
