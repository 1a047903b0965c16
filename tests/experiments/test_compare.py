"""``gce compare``: grouping by non-seed overrides, mean ± std over seeds, files, errors."""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from gce.commands import compare as compare_command
from gce.errors import UserError
from gce.experiments.compare import compare, find_runs, read_run, to_markdown
from gce.metrics.evaluate import EvaluationResult
from gce.metrics.protocols import PROTOCOLS
from gce.metrics.tables import write_tables

PROTOCOL = PROTOCOLS["nocs"]


def write_run(
    store: Path,
    digest: str,
    overrides: list[str],
    value: float,
    *,
    seed: int = 0,
    iou: str = "legacy",
    stage: str = "pose",
    plugins: list[dict] | None = None,
    torch_threads: int | None = None,
) -> Path:
    """An artifact dir as the pose stage writes it; every AP is ``value`` (class c: + c)."""
    classes = len(PROTOCOL.classes)
    offsets = np.append(np.arange(classes, dtype=float), np.nan)  # mean row filled below
    iou_ap = np.tile((value + offsets)[:, None], (1, 4)) / 100
    pose_ap = np.tile((value + offsets)[:, None, None], (1, 3, 3)) / 100
    iou_ap[-1] = iou_ap[:-1].mean(axis=0)
    pose_ap[-1] = pose_ap[:-1].mean(axis=0)
    pose_ap[2, 0, 0] = np.nan  # 'camera' absent at 5deg2cm: stays NaN
    result = EvaluationResult(
        PROTOCOL,
        iou,
        5,
        PROTOCOL.iou_thresholds,
        (*PROTOCOL.degrees, 360),
        (*PROTOCOL.shifts_cm, 100),
        iou_ap,
        pose_ap,
    )
    path = store / stage / digest
    write_tables(result, path)
    record = {
        "stage": stage,
        "hash": digest,
        "recipe": "recipes/tiny.yaml",
        "overrides": overrides,
        "run_dir": f"runs/tiny/{stage}/20260101-000000-{digest[:6]}",
        "config": {"seed": seed},
        "test": {},
        **({"plugins": plugins} if plugins is not None else {}),
        **({"torch_threads": torch_threads} if torch_threads is not None else {}),
    }
    (path / "artifact.json").write_text(json.dumps(record))
    return path


@pytest.fixture
def store(tmp_path: Path) -> Path:
    root = tmp_path / "runs" / "artifacts"
    write_run(root, "a0", ["pose.epochs=1", "pose.fusion=gce_key", "seed=0", "pose.seed=0"], 10)
    write_run(root, "a1", ["pose.epochs=1", "pose.fusion=gce_key", "seed=1", "pose.seed=1"], 20)
    write_run(root, "b0", ["pose.epochs=1", "pose.fusion=gce_value", "seed=0", "pose.seed=0"], 40)
    write_run(root, "b1", ["pose.epochs=1", "pose.fusion=gce_value", "seed=1", "pose.seed=1"], 44)
    (root / "shape_stage1" / "s0").mkdir(parents=True)  # no metrics: ignored
    (root / "shape_stage1" / "s0" / "artifact.json").write_text("{}")
    return root


def test_groups_by_non_seed_overrides_with_mean_and_sample_std(store: Path) -> None:
    result = compare(find_runs([store]))
    assert [g.label for g in result.groups] == ["pose.fusion=gce_key", "pose.fusion=gce_value"]
    key, value = result.groups
    assert key.seeds == [0, 1] and len(key.runs) == 2
    mean, std = key.stats[("bottle", "5deg2cm")]  # bottle is class 0: the run's value
    assert mean == pytest.approx(15.0) and std == pytest.approx(np.std([10, 20], ddof=1))
    mean, std = value.stats[("mug", "IoU50")]  # mug is class 5
    assert mean == pytest.approx(47.0) and std == pytest.approx(np.std([45, 49], ddof=1))
    mean, _ = value.stats[("mean", "10deg5cm")]
    assert mean == pytest.approx(42 + 2.5)
    mean, std = key.stats[("camera", "5deg2cm")]
    assert math.isnan(mean) and math.isnan(std)
    assert result.metrics == (
        "IoU25",
        "IoU50",
        "IoU75",
        "5deg2cm",
        "5deg5cm",
        "10deg2cm",
        "10deg5cm",
    )


def test_single_run_has_no_std_and_table_says_so(tmp_path: Path) -> None:
    run = write_run(tmp_path, "c0", [], 30)
    result = compare(find_runs([run]), ["IoU25"])
    (group,) = result.groups
    assert group.label == "tiny" and group.seeds == [0]
    text = to_markdown(result)
    assert "| tiny | 1 | 0 | 32.5 |" in text and "±" not in text.split("\n", 1)[1]


def test_cli_writes_markdown_and_csv(
    store: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    parser = argparse.ArgumentParser()
    compare_command.add_arguments(parser)
    out = tmp_path / "table"
    args = parser.parse_args([str(store), "--out", str(out), "--metrics", "5deg2cm,10deg5cm"])
    assert compare_command.run(args) == 0
    printed = capsys.readouterr().out
    assert "pose.fusion=gce_value" in printed and "44.5 ± 2.8" in printed
    markdown = (out / "compare.md").read_text()
    assert "| pose.fusion=gce_key | 2 | 0,1 | 17.5 ± 7.1 | 17.5 ± 7.1 |" in markdown
    rows = list(csv.DictReader((out / "compare.csv").open()))
    assert len(rows) == 2 * (len(PROTOCOL.classes) + 1)
    mug = next(r for r in rows if r["run"] == "pose.fusion=gce_key" and r["category"] == "mug")
    assert float(mug["10deg5cm"]) == pytest.approx(20.0) and mug["seeds"] == "0,1"
    assert float(mug["10deg5cm_std"]) == pytest.approx(np.std([15, 25], ddof=1), abs=1e-4)
    per_run = list(csv.DictReader((out / "compare_runs.csv").open()))
    assert len(per_run) == 4 * (len(PROTOCOL.classes) + 1)


def _points(version: str) -> list[dict]:
    return [
        {"component": "gce.fusions/gce_key", "distribution": "gce", "version": "0.1.0"},
        {"component": "gce.encoders/their_points", "distribution": "their-pts", "version": version},
    ]


def test_runs_of_another_plugin_version_are_not_seeds_of_one_group(tmp_path: Path) -> None:
    root = tmp_path / "artifacts"
    write_run(root, "p0", ["seed=0"], 10, plugins=_points("1.0"))
    write_run(root, "p1", ["seed=1"], 20, seed=1, plugins=_points("1.0"))
    write_run(root, "q0", ["seed=0"], 40, plugins=_points("2.0"))
    result = compare(find_runs([root]))
    assert [len(g.runs) for g in result.groups] == [2, 1]
    assert result.groups[1].label == "plugin=gce.encoders/their_points their-pts 2.0"
    out = tmp_path / "table"
    from gce.experiments.compare import write_comparison

    write_comparison(result, out)
    per_run = list(csv.DictReader((out / "compare_runs.csv").open()))
    assert per_run[0]["plugins"] == (
        "gce.fusions/gce_key gce 0.1.0 (built-in); gce.encoders/their_points their-pts 1.0"
    )


def test_artifact_dirs_passed_one_by_one_and_twice_count_once(store: Path) -> None:
    runs = find_runs([store / "pose" / "a0", store / "pose" / "a1", store / "pose" / "a0"])
    result = compare(runs)
    (group,) = result.groups
    assert group.seeds == [0, 1]


def test_run_log_directory_resolves_to_its_artifact(store: Path, tmp_path: Path) -> None:
    run_dir = tmp_path / "runs" / "tiny" / "pose" / "20260101-000000-b0"
    run_dir.mkdir(parents=True)
    (run_dir / "recipe.yaml").write_text("# resolved\nname: tiny\npaths: {runs: runs}\n")
    (run,) = find_runs([run_dir])
    assert run.hash == "b0" and run.seed == 0


def test_seed_from_config_when_not_overridden(tmp_path: Path) -> None:
    run = read_run(write_run(tmp_path, "d0", ["pose.epochs=1"], 1, seed=7))
    assert run.seed == 7 and run.group_key() == ("recipes/tiny.yaml", (("pose.epochs", "1"),))


def test_errors_are_user_errors(store: Path, tmp_path: Path) -> None:
    with pytest.raises(UserError, match="no finished runs"):
        find_runs([store / "shape_stage1"])
    with pytest.raises(UserError, match="no such directory"):
        find_runs([tmp_path / "nope"])
    with pytest.raises(UserError, match="Did you mean '10deg5cm'"):
        compare(find_runs([store]), ["10deg5cn"])
    other = write_run(tmp_path / "x", "e0", [], 1, iou="corrected")
    with pytest.raises(UserError, match="not comparable"):
        compare(find_runs([store / "pose" / "a0", other]))


def test_sweep_dir_without_finished_points_says_how_to_finish(tmp_path: Path) -> None:
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    state = {
        "command": "gce sweep r.yaml x=1,2",
        "final_stage": "pose",
        "grid": {"seed_keys": ["seed", "pose.seed"]},
        "points": [{"name": "x=1", "status": "failed"}, {"name": "x=2", "status": "pending"}],
    }
    (sweep / "sweep.json").write_text(json.dumps(state))
    with pytest.raises(UserError, match=r"1 failed, 1 pending.*gce sweep r.yaml x=1,2"):
        find_runs([sweep])


def test_sweep_point_reusing_another_sweeps_artifact_is_labelled_by_its_own_grid(
    store: Path, tmp_path: Path
) -> None:
    # a0/a1 were trained by a sweep over pose.fusion; this sweep's grid axis is pose.prior
    sweep = tmp_path / "sweeps" / "priors"
    sweep.mkdir(parents=True)
    points = [
        {
            "overrides": ["pose.prior.name=instance_semantic", f"seed={s}", f"pose.seed={s}"],
            "status": "done",
            "artifacts": {"pose": {"path": str(store / "pose" / digest)}},
        }
        for s, digest in ((0, "a0"), (1, "a1"))
    ]
    grid = {"fixed": ["pose.epochs=1"]}
    (sweep / "sweep.json").write_text(json.dumps({"points": points, "grid": grid}))
    runs = find_runs([sweep])
    assert [r.overrides.get("pose.prior.name") for r in runs] == ["instance_semantic"] * 2
    assert "pose.fusion" not in runs[0].overrides
    assert runs[0].overrides["pose.epochs"] == "1"  # the sweep's fixed overrides count too
    assert sorted(r.seed for r in runs) == [0, 1]
    (group,) = compare(runs).groups  # one configuration, two seeds
    assert group.seeds == [0, 1]


def test_whole_node_overrides_are_labelled_by_component_name(tmp_path: Path) -> None:
    root = tmp_path / "store"
    write_run(root, "n0", ["pose.fusion={name: gce_key, feature_dim: 128}"], 10)
    write_run(root, "n1", ["pose.fusion={name: none, feature_dim: 128}"], 20)
    labels = [g.label for g in compare(find_runs([root])).groups]
    assert [label.split("-")[0] for label in labels] == ["pose.fusion=gce_key", "pose.fusion=none"]
    assert all(len(label) < 40 for label in labels)
    # labels that would read the same fall back to the full overrides
    write_run(root, "n2", ["x=a b"], 30)
    write_run(root, "n3", ["x=a_b"], 40)
    labels = [g.label for g in compare(find_runs([root])).groups]
    assert "x=a b" in labels and "x=a_b" in labels


def test_every_table_says_how_absent_classes_enter_its_means(store: Path, tmp_path: Path) -> None:
    """The protocol's tables count an absent class as 0; compare's skip a run's nan cell."""
    from rich.console import Console

    from gce.experiments.compare import rich_tables

    protocol_table = (store / "pose" / "a0" / "metrics.md").read_text()
    assert "scores 0 (nan if it was predicted)" in protocol_table
    result = compare(find_runs([store]))
    assert "left out of that cell's mean over seeds" in to_markdown(result)
    console = Console(record=True, width=300)
    for table in rich_tables(result):
        console.print(table)
    assert "left out of that cell's mean over seeds" in console.export_text()


def test_runs_trained_at_different_thread_counts_are_flagged(tmp_path: Path) -> None:
    """Float results depend on the thread count, so the table says when its runs mix them."""
    from gce.experiments.compare import to_markdown, write_comparison

    root = tmp_path / "artifacts"
    write_run(root, "a0", ["seed=0"], 10, torch_threads=1)
    write_run(root, "a1", ["seed=1"], 20, seed=1, torch_threads=1)
    assert compare(find_runs([root])).notes == ()  # one count: nothing to say
    write_run(root, "old", ["seed=2"], 30, seed=2)  # written before the count was recorded
    assert compare(find_runs([root])).notes == ()
    write_run(root, "a3", ["seed=3"], 40, seed=3, torch_threads=2)
    result = compare(find_runs([root]))
    assert len(result.notes) == 1 and "(2 at 1, 1 at 2;" in result.notes[0]
    assert result.notes[0] in to_markdown(result)
    write_comparison(result, tmp_path / "table")
    per_run = list(csv.DictReader((tmp_path / "table" / "compare_runs.csv").open()))
    threads = {Path(r["artifact"]).name: r["torch_threads"] for r in per_run}
    assert threads == {"a0": "1", "a1": "1", "old": "", "a3": "2"}
