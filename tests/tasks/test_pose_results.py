"""The pose task's result dicts: the optional visibility entry follows the labels."""

from __future__ import annotations

import numpy as np

from gce.data.records import InstanceLabel
from gce.metrics.results_io import validate_result
from gce.tasks.pose import image_result


def _gt(visib: float | None) -> InstanceLabel:
    return InstanceLabel(
        mask_value=1,
        category=0,
        bbox=(0, 0, 4, 4),
        rotation=np.eye(3),
        translation=np.array([0.0, 0.0, 1.0]),
        size=np.array([0.1, 0.2, 0.1]),
        model_id="box-0",
        gt_index=0,
        visib_fract=visib,
    )


def _prediction() -> dict:
    return {
        "category": 0,
        "score": 0.9,
        "rotation": np.eye(3),
        "translation": np.array([0.0, 0.0, 1.0]),
        "size": np.array([0.1, 0.2, 0.1]),
    }


def test_result_dicts_carry_gt_visib_fract_only_when_every_gt_knows_it() -> None:
    known = image_result([_gt(0.4), _gt(1.0)], [_prediction()])
    np.testing.assert_array_equal(known["gt_visib_fract"], [0.4, 1.0])
    assert validate_result(known).gt_visib_fract.tolist() == [0.4, 1.0]
    partial = image_result([_gt(0.4), _gt(None)], [_prediction()])
    assert "gt_visib_fract" not in partial
    assert validate_result(partial).gt_visib_fract is None
