"""The vectorised protocol against the plain-loop reference on seeded random result sets."""

import warnings

import numpy as np
import pytest
from metrics_reference import (
    compute_3d_iou_new,
    compute_rt_error,
    reference_map,
)

from gce.metrics import matching
from gce.metrics.evaluate import evaluate_results
from gce.metrics.protocols import get_protocol
from gce.metrics.results_io import validate_result
from gce.metrics.synthetic import make_results

CASES = [(seed, protocol) for seed in range(100) for protocol in ("nocs", "housecat6d")]


@pytest.mark.parametrize(("seed", "protocol_name"), CASES)
def test_ap_arrays_identical_to_the_loop_reference(seed, protocol_name):
    protocol = get_protocol(protocol_name)
    variant = ("legacy", "corrected")[seed % 2]
    dtype = (np.float32, np.float64)[(seed // 2) % 2]
    results = make_results(
        seed, protocol, num_images=4, max_objects=4, tied_scores=seed % 5 == 0, dtype=dtype
    )
    expected_iou, expected_pose = reference_map(
        results,
        protocol.synset_names,
        protocol.symmetric,
        protocol.handle_class,
        protocol.degrees,
        protocol.shifts_cm,
        protocol.iou_thresholds,
        axis=0 if variant == "legacy" else 1,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        got = evaluate_results(results, protocol, variant, check_ties=False)
    np.testing.assert_array_equal(got.iou_ap, expected_iou[1:])
    np.testing.assert_array_equal(got.pose_ap, expected_pose[1:])


@pytest.mark.parametrize(
    "dtypes", [(np.float32, np.float32), (np.float64, np.float32), (np.float32, np.float64)]
)
def test_pair_geometry_is_bit_identical_to_the_per_pair_reference(dtypes):
    protocol = get_protocol("nocs")
    results = make_results(7, protocol, num_images=16, max_objects=5, dtype=np.float64)
    for r in results:
        for key in ("pred_RTs", "pred_scales"):
            r[key] = r[key].astype(dtypes[0])
        for key in ("gt_RTs", "gt_scales"):
            r[key] = r[key].astype(dtypes[1])
    checked = [validate_result(r, "case", 6) for r in results]
    blocks = matching.build_blocks(checked, protocol, ["legacy", "corrected"])
    compared = 0
    for block in blocks:
        r = checked[block.image]
        for a, p in enumerate(block.pred_index):
            for b, g in enumerate(block.gt_index):
                name = protocol.synset_names[block.class_id]
                sym = name in protocol.symmetric or (
                    name == "mug" and r.gt_handle_visibility[g] == 0
                )
                for variant, axis in (("legacy", 0), ("corrected", 1)):
                    ref = np.float32(
                        compute_3d_iou_new(
                            r.pred_RTs[p], r.gt_RTs[g], r.pred_scales[p], r.gt_scales[g], sym, axis
                        )
                    )
                    assert block.iou[variant][a, b].tobytes() == ref.tobytes()
                err = compute_rt_error(r.pred_RTs[p], r.gt_RTs[g], sym)
                assert block.errors[a, b].tobytes() == err.astype(np.float64).tobytes()
                compared += 1
    assert compared > 20


@pytest.mark.parametrize("seed", range(4))
def test_nan_inputs_follow_the_reference(seed):
    protocol = get_protocol("nocs")
    results = make_results(100 + seed, protocol, num_images=5, max_objects=4, dtype=np.float64)
    rng = np.random.default_rng(seed)
    for r in results:
        if len(r["pred_RTs"]):
            r["pred_RTs"][rng.integers(len(r["pred_RTs"])), rng.integers(3), rng.integers(4)] = (
                np.nan
            )
    expected_iou, expected_pose = reference_map(
        results,
        protocol.synset_names,
        protocol.symmetric,
        protocol.handle_class,
        protocol.degrees,
        protocol.shifts_cm,
        protocol.iou_thresholds,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        got = evaluate_results(results, protocol, "legacy", check_ties=False)
    np.testing.assert_array_equal(got.iou_ap, expected_iou[1:])
    np.testing.assert_array_equal(got.pose_ap, expected_pose[1:])
