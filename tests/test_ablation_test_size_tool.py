"""tools/ablation_test_size.py: bootstrap half-widths of a difference on the first K scenes."""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from gce.metrics.results_io import EvaluationWarning, write_results
from helpers.tool_modules import load_tool


@pytest.fixture(scope="module")
def tool():
    return load_tool("ablation_test_size.py")


def _results(scenes: int, noise: float, seed: int) -> list[tuple[str, dict]]:
    """Two mugs per frame, predictions off by Gaussian translation noise.

    Scenes 1-4 hold one frame each, the others four, so the image count tells which scenes a
    subset took.
    """
    rng = np.random.default_rng(seed)
    out = []
    for s in range(1, scenes + 1):
        for f in range(1 if s <= 4 else 4):
            RTs = np.stack([np.eye(4), np.eye(4)])
            RTs[:, :3, :3] *= 0.2
            RTs[:, :3, 3] = [[-0.5, 0.0, 1.0], [0.5, 0.0, 1.0]]
            predicted = RTs.copy()
            predicted[:, :3, 3] += rng.normal(0.0, noise, (2, 3))
            gt = {
                "gt_class_ids": np.array([6, 6], dtype=np.int32),
                "gt_RTs": RTs,
                "gt_scales": np.full((2, 3), 0.5),
                "gt_handle_visibility": np.ones(2, dtype=np.int64),
            }
            prediction = {
                "pred_class_ids": gt["gt_class_ids"].copy(),
                "pred_RTs": predicted,
                "pred_scales": gt["gt_scales"].copy(),
                "pred_scores": rng.random(2),
            }
            out.append((f"test_scene{s}/{f:06d}", {**gt, **prediction}))
    return out


def _same_results_twice(tmp_path: Path, scenes: int) -> list[str]:
    """Folders a and b holding one result set; returns their paths as arguments."""
    results = _results(scenes, 0.02, seed=0)
    for side in ("a", "b"):
        write_results(tmp_path / side, results)
    return [str(tmp_path / "a"), str(tmp_path / "b")]


def _run(tool, argv: list[str], monkeypatch: pytest.MonkeyPatch) -> dict:
    out = Path(argv[argv.index("--out") + 1])
    monkeypatch.setattr(sys, "argv", ["ablation_test_size.py", *argv])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", EvaluationWarning)
        assert tool.main() == 0
    return json.loads(out.read_text())


def test_identical_networks_differ_by_zero_with_zero_width(
    tool, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    argv = [*_same_results_twice(tmp_path, 12), "--scenes", "2,12", "--protocol", "nocs"]
    report = _run(
        tool, [*argv, "--resamples", "200", "--out", str(tmp_path / "r.json")], monkeypatch
    )
    assert [row["scenes"] for row in report["rows"]] == [2, 12]
    assert [row["images"] for row in report["rows"]] == [2, 36]
    for row in report["rows"]:
        for metric in tool.METRICS:
            assert row[metric] == {"difference": 0.0, "half_width": 0.0}


def test_the_half_width_narrows_with_more_scenes_taken_in_natural_order(
    tool, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    write_results(tmp_path / "a", _results(40, 0.03, seed=1))
    write_results(tmp_path / "b", _results(40, 0.03, seed=2))
    argv = [str(tmp_path / "a"), str(tmp_path / "b"), "--scenes", "4,40", "--protocol", "nocs"]
    report = _run(tool, [*argv, "--out", str(tmp_path / "r.json")], monkeypatch)
    few, many = report["rows"]
    # the first 4 scenes are test_scene1-4 (4 images), not test_scene1, 10, 11, 12 of a plain
    # sort (13 images)
    assert few["images"] == 4 and many["images"] == 148
    assert many["10deg5cm"]["half_width"] < 0.75 * few["10deg5cm"]["half_width"]


def test_more_scenes_than_the_folders_hold_is_refused(
    tool, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(sys, "argv", ["t", *_same_results_twice(tmp_path, 3), "--scenes", "5"])
    with pytest.raises(SystemExit, match="2"):
        tool.main()
