"""tools/time_demo.py: per-stage times from the runner's lines, metrics, mean and spread."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from helpers.tool_modules import load_tool


@pytest.fixture(scope="module")
def tool():
    return load_tool("time_demo.py")


def test_stage_times_come_from_running_and_done_lines(tool) -> None:
    lines = [
        (0.5, "generating SynthCat"),
        (20.0, "[shape_stage1] running: artifact a, logs in runs/x"),
        (50.0, "Epoch 3/9"),
        (55.0, "[shape_stage1] done: runs/artifacts/shape_stage1/a"),
        (55.1, "[prototypes] skipped: artifact b exists (p); --force reruns it"),
        (56.0, "[pose] running: artifact c, logs in runs/y"),
        (900.0, "[pose] done: runs/artifacts/pose/c"),
        (905.5, "test table"),
    ]
    times = tool.stage_times(lines, 0.0)
    assert times["data"] == 20.0
    assert times["shape_stage1"] == 35.0 and times["pose"] == 844.0
    assert times["prototypes"].startswith("skipped")
    assert times["after_last_stage"] == 5.5


def test_metrics_are_read_from_the_pose_artifact(tool, tmp_path: Path) -> None:
    artifact = tmp_path / "artifacts" / "pose" / "abc"
    artifact.mkdir(parents=True)
    (artifact / "test_metrics.json").write_text(json.dumps({"IoU75": 41.234, "10deg5cm": None}))
    assert tool.test_metrics(tmp_path) == {"IoU75": 41.23}
    assert tool.test_metrics(tmp_path / "nowhere") == {}


def test_summary_is_mean_and_sample_std_over_seeds(tool) -> None:
    runs = [
        {"wall_min": 14.0, "metrics": {"IoU75": 40.0, "10deg5cm": 20.0}},
        {"wall_min": 16.0, "metrics": {"IoU75": 44.0}},
    ]
    summary = tool.summarise(runs)
    assert summary["IoU75"] == {"mean": 42.0, "std": 2.83}
    assert summary["10deg5cm"] == {"mean": 20.0, "std": 0.0}  # one value: no spread
    assert summary["wall_min"]["mean"] == 15.0
