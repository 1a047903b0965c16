"""Property-based checks (hypothesis) of the geometric and evaluation invariants."""

from __future__ import annotations

import numpy as np
import torch
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from gce.geometry.boxes import box_iou_3d
from gce.geometry.rotations import (
    axis_angle_to_matrix,
    canonicalize_symmetric_y,
    matrix_to_axis_angle,
    matrix_to_rotation_6d,
    rotation_6d_to_matrix,
)
from gce.metrics.evaluate import evaluate_results
from gce.metrics.synthetic import make_results

FAST = settings(max_examples=30, deadline=None)
angles = st.floats(-3.0, 3.0, allow_nan=False)
axis = st.tuples(angles, angles, angles)


@FAST
@given(axis)
def test_rotation_conversions_round_trip(vector: tuple[float, float, float]) -> None:
    rotation = axis_angle_to_matrix(torch.tensor([vector], dtype=torch.float64))
    torch.testing.assert_close(rotation_6d_to_matrix(matrix_to_rotation_6d(rotation)), rotation)
    torch.testing.assert_close(
        axis_angle_to_matrix(matrix_to_axis_angle(rotation)), rotation, atol=1e-6, rtol=0
    )


def _box(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    transform = np.eye(4)
    scale = rng.uniform(0.5, 1.5)
    transform[:3, :3] = scale * Rotation.from_rotvec(rng.normal(0, 0.3, 3)).as_matrix()
    transform[:3, 3] = rng.normal(0, 0.1, 3)
    size = rng.uniform(0.2, 1.0, 3)
    return transform, size / np.linalg.norm(size)


@FAST
@given(st.integers(0, 10**6), st.integers(0, 10**6))
def test_iou_is_symmetric_and_bounded(seed_a: int, seed_b: int) -> None:
    (rt_a, s_a), (rt_b, s_b) = _box(seed_a), _box(seed_b)
    for variant in ("legacy", "corrected"):
        iou = box_iou_3d(rt_a, s_a, rt_b, s_b, variant)
        assert 0.0 <= iou <= 1.0 + 1e-9
    assert abs(box_iou_3d(rt_a, s_a, rt_a, s_a, "corrected") - 1.0) < 1e-9
    corrected = box_iou_3d(rt_a, s_a, rt_b, s_b, "corrected")
    assert abs(corrected - box_iou_3d(rt_b, s_b, rt_a, s_a, "corrected")) < 1e-9


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 10**6), st.randoms(use_true_random=False))
def test_evaluation_does_not_depend_on_image_order(seed: int, shuffler) -> None:
    results = make_results(seed, "nocs", num_images=12, dtype=np.float64)
    scores = np.concatenate([r["pred_scores"] for r in results])
    classes = np.concatenate([r["pred_class_ids"] for r in results])
    assume(
        all(
            len(np.unique(scores[classes == c])) == (classes == c).sum() for c in np.unique(classes)
        )
    )  # the property needs distinct scores per class
    shuffled = list(results)
    shuffler.shuffle(shuffled)
    a = evaluate_results(results, "nocs", check_ties=False)
    b = evaluate_results(shuffled, "nocs", check_ties=False)
    np.testing.assert_array_equal(a.iou_ap, b.iou_ap)
    np.testing.assert_array_equal(a.pose_ap, b.pose_ap)


@FAST
@given(axis, st.floats(-np.pi, np.pi, allow_nan=False))
def test_symmetric_canonical_rotation_ignores_turns_about_y(
    vector: tuple[float, float, float], theta: float
) -> None:
    rotation = Rotation.from_rotvec(vector).as_matrix()
    about_y = Rotation.from_rotvec([0.0, theta, 0.0]).as_matrix()
    canonical = canonicalize_symmetric_y(rotation)
    if abs(rotation[0, 0] + rotation[2, 2]) + abs(rotation[0, 2] - rotation[2, 0]) < 1e-6:
        return  # y axis flipped: every member of the orbit has the same trace
    np.testing.assert_allclose(canonicalize_symmetric_y(rotation @ about_y), canonical, atol=1e-9)
    assert np.trace(canonical) >= np.trace(rotation @ about_y) - 1e-9
