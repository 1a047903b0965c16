"""``gce evaluate`` through its verb module."""

import argparse
import json

import pytest

from gce.commands import evaluate as command
from gce.errors import UserError
from gce.metrics.results_io import write_result
from gce.metrics.synthetic import make_results


def _run(argv):
    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    return command.run(parser.parse_args(argv))


@pytest.fixture(scope="module")
def nocs_folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("nocs")
    for k, result in enumerate(make_results(3, "nocs", 12)):
        write_result(root / f"results_test_scene_1_{k:04d}.pkl", result)
    return root


def test_prints_the_table_and_writes_outputs(nocs_folder, tmp_path, capsys):
    assert _run([str(nocs_folder), "--protocol", "nocs", "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    assert "IoU legacy" in printed and "5deg2cm" in printed and "mean" in printed
    for name in (
        "metrics.md",
        "metrics.csv",
        "metrics.json",
        "curve_iou.png",
        "curve_rotation.png",
        "curve_translation.png",
    ):
        assert (tmp_path / name).stat().st_size > 0
    document = json.loads((tmp_path / "metrics.json").read_text())
    assert list(document) == ["protocol", "iou", "classes", "thresholds", "ap", "metrics"]
    assert document["protocol"] == "nocs" and document["iou"] == "legacy"
    assert document["thresholds"] == {
        "iou": [0.1, 0.25, 0.5, 0.75],
        "degrees": [5.0, 10.0, 360.0],
        "shifts_cm": [2.0, 5.0, 100.0],
    }
    assert len(document["ap"]["iou"]) == 7 and len(document["ap"]["iou"][0]) == 4
    assert [
        len(document["ap"]["pose"]),
        len(document["ap"]["pose"][0]),
        len(document["ap"]["pose"][0][0]),
    ] == [7, 3, 3]
    iou25 = document["metrics"]["IoU25"]
    assert iou25["mean"] == pytest.approx(document["ap"]["iou"][-1][1] * 100)
    assert set(iou25["per_class"]) == set(document["classes"])
    assert "IoU legacy" in (tmp_path / "metrics.md").read_text()
    assert (tmp_path / "metrics.csv").read_text().startswith("protocol,iou,class,IoU25")


def test_housecat_reports_both_iou_variants(tmp_path, capsys):
    results_dir = tmp_path / "results"
    for k, result in enumerate(make_results(4, "housecat6d", 6, tied_scores=True)):
        write_result(results_dir / "test_scene1" / f"{k:06d}.pkl", result)
    out = tmp_path / "out"
    assert _run([str(results_dir), "--protocol", "housecat6d", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "IoU legacy" in captured.out and "IoU corrected" in captured.out
    assert "10deg10cm" in captured.out
    assert "share their score" in captured.err  # every oracle score is 1.0
    assert json.loads((out / "metrics.json").read_text())["iou"] == "legacy"
    assert json.loads((out / "metrics-corrected.json").read_text())["iou"] == "corrected"


def test_custom_grid_and_single_variant(nocs_folder, tmp_path):
    argv = [
        str(nocs_folder),
        "--protocol",
        "nocs",
        "--iou",
        "corrected",
        "--degrees",
        "15",
        "--shifts",
        "3,7",
        "--iou-thresholds",
        "0.1,0.6",
        "--out",
        str(tmp_path),
    ]
    assert _run(argv) == 0
    document = json.loads((tmp_path / "metrics.json").read_text())
    assert document["iou"] == "corrected"
    assert document["thresholds"]["degrees"] == [15.0, 360.0]
    assert document["thresholds"]["shifts_cm"] == [3.0, 7.0, 100.0]
    assert "15deg7cm" in document["metrics"] and "IoU60" in document["metrics"]


def test_empty_folder_is_a_user_error(tmp_path):
    with pytest.raises(UserError, match="no result pickles"):
        _run([str(tmp_path), "--protocol", "nocs"])


def test_bad_threshold_list_is_rejected_by_the_parser(nocs_folder):
    with pytest.raises(SystemExit):
        _run([str(nocs_folder), "--protocol", "nocs", "--degrees", "five"])
