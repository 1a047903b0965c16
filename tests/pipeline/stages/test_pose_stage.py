"""The pose stage end to end on tiny SynthCat: fit, test table, result files, reuse."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gce.cli import main
from gce.metrics.evaluate import evaluate_path
from helpers.tiny_recipes import TINY_POSE


@pytest.fixture
def recipe(tmp_path: Path, synthcat_root: Path) -> Path:
    path = tmp_path / "tiny_pose.yaml"
    path.write_text(TINY_POSE.format(runs=tmp_path / "runs", root=synthcat_root))
    return path


def test_fit_trains_tests_and_writes_result_files(
    recipe: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["fit", str(recipe)]) == 0
    store = tmp_path / "runs" / "artifacts" / "pose"
    (artifact,) = [p for p in store.iterdir() if not p.name.startswith(".")]
    record = json.loads((artifact / "artifact.json").read_text())
    logged = json.loads((artifact / "test_metrics.json").read_text())
    assert record["test"] == logged and "5deg2cm" in logged
    assert (artifact / "network.pt").is_file() and (artifact / "last.ckpt").is_file()
    results = sorted((artifact / "results").rglob("*.pkl"))
    assert results and all(p.parent.name.startswith("test_scene") for p in results)
    # the written result files score exactly as the logged table
    (scored,) = evaluate_path(artifact / "results", "housecat6d", iou="legacy")
    table = scored.metrics()
    for name, value in logged.items():
        assert table[name]["mean"] == pytest.approx(value, nan_ok=True), name
    written = json.loads((artifact / "metrics.json").read_text())
    assert written["ap"] == json.loads(json.dumps(scored.to_json()))["ap"]
    assert "NOT PRETRAINED" in capsys.readouterr().err
    metrics_csv = next((tmp_path / "runs" / "tiny_pose" / "pose").rglob("metrics.csv"))
    assert "train/total" in metrics_csv.read_text().splitlines()[0]

    assert main(["fit", str(recipe)]) == 0
    assert "skipped" in capsys.readouterr().err


def test_gce_test_and_validate_reload_the_trained_network(
    recipe: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["test", str(recipe)]) == 2  # nothing trained yet
    assert "Run `gce fit" in capsys.readouterr().err
    assert main(["fit", str(recipe)]) == 0
    (artifact,) = [
        p
        for p in (tmp_path / "runs" / "artifacts" / "pose").iterdir()
        if not p.name.startswith(".")
    ]
    out = tmp_path / "retest"
    assert main(["test", str(recipe), "--out", str(out)]) == 0
    assert (
        json.loads((out / "metrics.json").read_text())["ap"]
        == json.loads((artifact / "metrics.json").read_text())["ap"]
    )
    assert main(["validate", str(recipe), "--out", str(tmp_path / "val")]) == 0
    assert "val/5deg2cm" in capsys.readouterr().out


def test_test_table_caveats_name_synthetic_data_and_a_non_pretrained_encoder() -> None:
    from types import SimpleNamespace

    from gce.data.datamodules import HouseCat6DDataModule, SynthCatDataModule
    from gce.pipeline.stages.pose import result_caveats

    demo = SimpleNamespace(image_encoder=SimpleNamespace(pretrained=False))
    paper = SimpleNamespace(image_encoder=SimpleNamespace(pretrained=True))
    notes = result_caveats(SynthCatDataModule.__new__(SynthCatDataModule), demo)
    assert len(notes) == 2
    assert "SYNTHETIC" in notes[0] and "NOT PRETRAINED" in notes[1]
    assert result_caveats(HouseCat6DDataModule.__new__(HouseCat6DDataModule), paper) == []


def test_a_category_without_training_instances_stops_fit_before_stage1_trains(
    tmp_path: Path,
    synthcat_root: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """The cups of the frames stay, their training CAD models go: no stage-1 model of 'cup'."""
    from gce.data.housecat6d import HouseCat6D

    every = HouseCat6D.training_instances
    cup = HouseCat6D.categories.index("cup")
    monkeypatch.setattr(
        HouseCat6D,
        "training_instances",
        lambda self: [(m, c) for m, c in every(self) if c != cup],
    )
    recipes = Path(__file__).parents[3] / "recipes"
    runs = tmp_path / "runs"
    argv = [
        "fit",
        str(recipes / "synthcat.yaml"),
        str(recipes / "tiny.yaml"),
        f"paths.runs={runs}",
        f"data.root={synthcat_root}",
        "data.generate=null",
    ]
    assert main(argv) == 2
    error = capsys.readouterr().err
    assert "no training instance for stage 1 to fit: cup (in train" in error
    assert "Nothing was trained" in error
    assert not (runs / "artifacts" / "shape_stage1").exists()
    # the AG-Pose baseline reads no shape stage: nothing to check, it trains
    baseline = [
        "fit",
        str(recipes / "agpose_housecat.yaml"),
        str(recipes / "tiny_baseline.yaml"),
        f"paths.runs={runs}",
        f"data.root={synthcat_root}",
        "~pose.image_encoder",
        "pose.image_encoder={name: vit_demo, embed_dim: 24, depth: 1, num_heads: 2, "
        "image_size: 56}",
        "pose.observation_tokens=value",
        "trainer.accelerator=cpu",
        "trainer.devices=1",
        "trainer.strategy=auto",
    ]
    assert main(baseline) == 0
