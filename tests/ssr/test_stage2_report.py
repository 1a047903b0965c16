"""Stage-2 report: the prototype baseline, side-by-side numbers, writers."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from gce.errors import DataError
from gce.pipeline.stages.shape_stage2 import check_instance_order
from gce.ssr.shape_bank import ShapeBank
from gce.ssr.stage2_report import evaluate_stage2, write_stage2_report
from helpers.synthetic_shapes import partial_clouds, synthetic_stage1, tiny_regressor


def _batches(category: list[int]) -> list[dict]:
    ids = [f"m{c}" for c in category]
    return [
        {
            "points": partial_clouds(len(category)) + 0.3,
            "category": torch.tensor(category),
            "model_id": ids,
        }
    ]


def test_untrained_stage2_equals_the_prototype_and_exact_targets_score_zero(
    tmp_path: Path,
) -> None:
    stage1 = synthetic_stage1()
    bank = ShapeBank.from_artifacts(stage1, tiny_regressor(stage1))

    def prototypes_as_targets(ids: list[str]) -> torch.Tensor:
        return stage1.prototypes[[int(m[1:]) for m in ids]]

    report = evaluate_stage2(bank, _batches([0, 1, 1]), prototypes_as_targets)
    assert report.categories == ["cat0", "cat1"] and report.samples == {"cat0": 1, "cat1": 2}
    assert report.stage2 == report.prototype == {"cat0": 0.0, "cat1": 0.0}

    def shifted(ids: list[str]) -> torch.Tensor:
        return prototypes_as_targets(ids) + torch.tensor([0.01, 0.0, 0.0])

    report = evaluate_stage2(bank, _batches([0, 1]), shifted)
    # every point is 1 cm from its twin: squared two-way mean ≤ 2 · 1e-4, ×1e3 ≤ 0.2
    assert 0 < report.prototype["cat0"] <= 0.2 + 1e-6
    assert report.stage2 == report.prototype and not report.beats_prototype
    paths = write_stage2_report(report, tmp_path)
    assert "Prototype alone" in paths["markdown"].read_text()
    assert paths["csv"].read_text().splitlines()[-1].startswith("Average,2,")
    assert '"beats_prototype": false' in paths["json"].read_text()


def test_instance_table_must_be_the_stage1_code_table() -> None:
    rows = [("a", 0), ("b", 1)]
    check_instance_order(rows, list(rows), "artifact")
    with pytest.raises(DataError, match=r"row 1 is \('c', 1\) in the data but \('b', 1\)"):
        check_instance_order([("a", 0), ("c", 1)], rows, "artifact")
    with pytest.raises(DataError, match="3 rows"):
        check_instance_order([*rows, ("d", 0)], rows, "artifact")


def test_the_report_breaks_chamfer_down_by_visible_fraction(tmp_path: Path) -> None:
    stage1 = synthetic_stage1()
    bank = ShapeBank.from_artifacts(stage1, tiny_regressor(stage1))

    def shifted(ids: list[str]) -> torch.Tensor:
        return stage1.prototypes[[int(m[1:]) for m in ids]] + torch.tensor([0.01, 0.0, 0.0])

    batches = _batches([0, 1, 1, 0])
    batches[0]["visib_fract"] = torch.tensor([0.1, 0.2, 0.9, 1.0])
    report = evaluate_stage2(bank, batches, shifted)
    assert report.visibility_absent is None
    assert list(report.by_visibility) == ["[0, 0.3)", "[0.6, 1]"]  # no view in [0.3, 0.6)
    low, high = report.by_visibility["[0, 0.3)"], report.by_visibility["[0.6, 1]"]
    assert low["samples"] == {"cat0": 1, "cat1": 1} and high["samples"] == {"cat0": 1, "cat1": 1}
    # the bins partition the views: sample-weighted per-bin values give the overall ones
    for name in ("cat0", "cat1"):
        pooled = (low["prototype"][name] + high["prototype"][name]) / 2
        assert pooled == pytest.approx(report.prototype[name])
    paths = write_stage2_report(report, tmp_path)
    assert "## By visible fraction" in paths["markdown"].read_text()
    assert paths["csv"].read_text().splitlines()[-1].startswith("Average,2,")
    batches[0]["visib_fract"] = torch.tensor([0.1, -1.0, 0.9, 1.0])  # one view without it
    report = evaluate_stage2(bank, batches, shifted)
    assert report.by_visibility is None and "1 of 4 views" in report.visibility_absent
    assert "By visible fraction: unavailable" in report.to_markdown()
