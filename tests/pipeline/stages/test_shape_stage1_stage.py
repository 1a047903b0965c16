"""The shape_stage1 stage through gce fit on tiny SynthCat: artifact, report, reuse."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gce.cli import main
from gce.ssr.stage1_artifact import load_stage1_artifact

RECIPE = """
stages: [shape_stage1]
paths: {{runs: {runs}}}
trainer: {{accelerator: cpu, devices: 1, enable_progress_bar: false}}
data: {{name: synthcat, root: {root}, num_workers: 0}}
shape_stage1:
  num_points: 64
  dense_points: 500
  epochs: 12
  phase_max_epochs: 2
  plateau_patience: 2
  kmeans_iterations: 2
"""


def test_stage1_fits_writes_artifact_and_report_and_is_reused(
    tmp_path: Path, synthcat_root: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    recipe = tmp_path / "shape.yaml"
    recipe.write_text(RECIPE.format(runs=tmp_path / "runs", root=synthcat_root))
    assert main(["fit", str(recipe)]) == 0
    (artifact_dir,) = (tmp_path / "runs" / "artifacts" / "shape_stage1").iterdir()
    artifact = load_stage1_artifact(artifact_dir)
    assert artifact.prototypes.shape[1:] == (64, 3)
    trained = {artifact.category_names[k] for k in artifact.trained_categories()}
    assert trained == {"box", "bottle", "cup"}
    record = json.loads((artifact_dir / "artifact.json").read_text())
    assert set(record["chamfer_x1e-3"]) == trained
    assert "Average" in (artifact_dir / "reconstruction.md").read_text()
    assert "Average" in capsys.readouterr().err  # the report is printed
    assert main(["fit", str(recipe)]) == 0
    assert "skipped" in capsys.readouterr().err
    # a pose-only option does not change the stage-1 artifact
    assert main(["fit", str(recipe), "pose.epochs=3"]) == 0
    assert "skipped" in capsys.readouterr().err
