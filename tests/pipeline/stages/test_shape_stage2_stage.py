"""shape_stage2 through gce fit on tiny SynthCat: artifact, report, reuse, and a pose fit on it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from gce.cli import main
from gce.config.recipe import load_recipe
from gce.pipeline.stages.shape_stage2 import ShapeStage2Stage
from gce.pipeline.store import Artifact
from gce.ssr.shape_bank import load_shape_bank
from gce.ssr.stage2_artifact import load_stage2_artifact
from helpers.tiny_recipes import TINY_NETWORK

TINY_ENCODER = """
    name: pointnet2_msg
    npoints: [32, 8]
    radii: [[0.05, 0.1], [0.1, 0.2]]
    nsamples: [[4, 8], [4, 8]]
    sa_mlps: [[[8, 16], [8, 16]], [[16, 16], [16, 16]]]
    fp_mlps: [[16, 16], [32]]"""

SHAPE_RECIPE = """
stages: [shape_stage1, shape_stage2]
paths: {{runs: {runs}}}
trainer: {{accelerator: cpu, devices: 1, enable_progress_bar: false, log_every_n_steps: 1}}
data: {{name: synthcat, root: {root}, num_workers: 0, num_points: 128, model_points: 64,
        image_size: 56, batch_size: 4, eval_batch_size: 16}}
shape_stage1:
  num_points: 64
  dense_points: 500
  epochs: 12
  phase_max_epochs: 2
  plateau_patience: 2
  kmeans_iterations: 2
shape_stage2:
  encoder:{encoder}
  head_hidden: [32]
  epochs: 3
  batch_size: 4
"""

POSE = (
    """
pose:
  image_encoder: {{name: vit_demo, embed_dim: 24, depth: 1, num_heads: 2, image_size: 56}}
  observation_tokens: value
  point_encoder:{encoder}
  prior: {{name: instance_geometry}}
  fusion:
    name: gce_key
    feature_dim: 32
    positional_dim: 16
    num_heads: 2
    geometry_dim: 16
    geometry_encoder:{geometry}
"""
    + TINY_NETWORK
    + """  epochs: 1
  checkpoint_every_n_epochs: null
"""
)


@pytest.fixture(scope="module")
def shape_run(tmp_path_factory: pytest.TempPathFactory, synthcat_root: Path) -> Path:
    """The shape recipe fitted once (its directory holds the recipe and ``runs/``)."""
    directory = tmp_path_factory.mktemp("stage2")
    recipe = directory / "shape2.yaml"
    recipe.write_text(
        SHAPE_RECIPE.format(runs=directory / "runs", root=synthcat_root, encoder=TINY_ENCODER)
    )
    assert main(["fit", str(recipe)]) == 0
    return directory


def _artifact(directory: Path, stage: str) -> Path:
    store = directory / "runs" / "artifacts" / stage
    (path,) = [p for p in store.iterdir() if not p.name.startswith(".")]
    return path


def test_stage2_writes_the_regressor_and_reports_it_against_the_prototype(
    shape_run: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    stage2_dir = _artifact(shape_run, "shape_stage2")
    record = json.loads((stage2_dir / "artifact.json").read_text())
    assert record["val_split"] == "val"
    scored = set(record["stage2_chamfer_x1e-3"])  # the val split's categories
    assert scored and scored <= {"box", "bottle", "cup"}
    assert set(record["prototype_chamfer_x1e-3"]) == scored
    assert all(v > 0 for v in record["stage2_chamfer_x1e-3"].values())
    report = (stage2_dir / "stage2.md").read_text()
    assert "Stage 2 (partial input)" in report and "Prototype alone" in report
    csv_rows = (stage2_dir / "stage2.csv").read_text().splitlines()
    assert csv_rows[0] == "category,samples,stage2_e-3,prototype_e-3,visible"
    overall = [row for row in csv_rows[1:] if row.endswith(",all")]
    assert len(overall) == len(scored) + 1 and overall[-1].startswith("Average")
    # SynthCat labels carry visib_fract: the report breaks the chamfer down by it
    assert "## By visible fraction" in report and len(csv_rows) > len(overall) + 1
    assert any(p.name == "stage2.md" for p in (shape_run / "runs" / "shape2").rglob("*"))
    # the artifact rebuilds without Lightning state and feeds the shape bank
    artifact = load_stage2_artifact(stage2_dir)
    assert {"box", "bottle", "cup"} <= set(artifact.category_names)
    assert artifact.encoder["name"] == "pointnet2_msg" and artifact.encoder["npoints"] == [32, 8]
    inputs = {
        "shape_stage1": Artifact("shape_stage1", "x", _artifact(shape_run, "shape_stage1")),
        "shape_stage2": Artifact("shape_stage2", "y", stage2_dir),
    }
    bank = load_shape_bank(inputs, None)
    category = torch.tensor([artifact.category_names.index(n) for n in ("box", "cup")])
    reconstruction = bank.reconstruct(torch.randn(2, 128, 3) * 0.05, category)
    assert reconstruction.shape == (2, 64, 3) and bank.semantic_dim == 0
    # data options only the pose stage reads keep both shape artifacts
    capsys.readouterr()
    overrides = ["data.image_size=28", "data.model_points=32", "data.eval_batch_size=4"]
    assert main(["fit", str(shape_run / "shape2.yaml"), *overrides]) == 0
    err = capsys.readouterr().err
    assert "[shape_stage1] skipped" in err and "[shape_stage2] skipped" in err


def test_stage2_uses_the_paper_augmentation(shape_run: Path) -> None:
    loaded = load_recipe(shape_run / "shape2.yaml")
    stage = ShapeStage2Stage(loaded)
    datamodule = stage._datamodule(loaded.recipe.data.build(loaded.registry))
    augment = datamodule.config.augment_train
    assert datamodule.config.stage == 2
    assert (augment.geometric, augment.geometric_p, augment.rotation_deg) == (True, 0.5, 20.0)
    assert tuple(augment.scale_range) == (1.0, 1.0) and augment.shift == 0.0
    assert not augment.photometric


def test_pose_fit_with_the_instance_geometry_prior_reuses_the_shape_stages(
    shape_run: Path, synthcat_root: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = SHAPE_RECIPE.format(
        runs=shape_run / "runs", root=synthcat_root, encoder=TINY_ENCODER
    ).replace("stages: [shape_stage1, shape_stage2]", "stages: [shape_stage1, shape_stage2, pose]")
    text += POSE.format(encoder=TINY_ENCODER, geometry=TINY_ENCODER.replace("\n", "\n  "))
    recipe = shape_run / "shape2.yaml"  # same name: same run folders, same artifacts
    recipe.write_text(text)
    assert main(["fit", str(recipe)]) == 0
    err = capsys.readouterr().err
    assert "[shape_stage1] skipped" in err and "[shape_stage2] skipped" in err
    pose_dir = _artifact(shape_run, "pose")
    record = json.loads((pose_dir / "artifact.json").read_text())
    assert set(record["inputs"]) == {"shape_stage1", "shape_stage2"}  # no prototypes needed
    assert record["inputs"]["shape_stage2"] == _artifact(shape_run, "shape_stage2").name
    assert "5deg2cm" in record["test"]


@pytest.mark.parametrize(
    ("prior", "consumed"),
    [
        ("none", ()),
        ("instance_geometry", ("shape_stage1", "shape_stage2")),
        ("mean_shape_semantic", ("shape_stage1", "prototypes")),
        ("instance_semantic", ("shape_stage1", "prototypes", "shape_stage2")),
    ],
)
def test_pose_consumes_only_the_stages_its_prior_reads(
    tmp_path: Path, synthcat_root: Path, prior: str, consumed: tuple[str, ...]
) -> None:
    from gce.pipeline.stages.pose import PoseStage

    recipe = tmp_path / "pose.yaml"
    recipe.write_text(f"stages: [pose]\ndata: {{name: synthcat, root: {synthcat_root}}}\n")
    fusion = ["pose.fusion={name: none}"] if prior == "none" else []
    loaded = load_recipe(recipe, [f"pose.prior.name={prior}", *fusion])
    assert PoseStage(loaded).consumes == consumed
