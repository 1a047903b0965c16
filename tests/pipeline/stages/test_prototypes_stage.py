"""The prototypes stage on tiny SynthCat: gce fit after shape_stage1, reuse, gce prototypes."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest
import torch

from gce.cli import main
from gce.commands import prototypes as prototypes_verb
from gce.config.recipe import load_recipe
from gce.errors import DataError, RecipeError
from gce.pipeline.runner import Pipeline
from gce.ssr.prototypes import load_prototypes
from gce.ssr.stage1_artifact import load_stage1_artifact

RECIPE = """
stages: [shape_stage1, prototypes]
paths: {{runs: {runs}}}
trainer: {{accelerator: cpu, devices: 1, enable_progress_bar: false}}
data: {{name: synthcat, root: {root}, num_workers: 0}}
shape_stage1:
  num_points: 64
  dense_points: 500
  epochs: 6
  phase_max_epochs: 1
  plateau_patience: 1
  kmeans_iterations: 2
prototypes:
  image_encoder: {{name: synthcat_parts, dim: 16, patch_size: 14}}
  image_size: 56
  knn: 8
"""

POSE = """
pose:
  fusion: {{name: {fusion}}}
  prior: {{name: instance_semantic, semantic_dim: 16}}
"""


def write_recipe(tmp_path: Path, root: Path, extra: str = "") -> Path:
    path = tmp_path / "proto.yaml"
    path.write_text(RECIPE.format(runs=tmp_path / "runs", root=root) + extra)
    return path


def verb(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    prototypes_verb.add_arguments(parser)
    return prototypes_verb.run(parser.parse_args(argv))


def test_fit_builds_prototypes_after_stage1_and_reuses_them(
    tmp_path: Path, synthcat_root: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    recipe = write_recipe(tmp_path, synthcat_root)
    assert main(["fit", str(recipe)]) == 0
    store = tmp_path / "runs" / "artifacts"
    (artifact_dir,) = [p for p in (store / "prototypes").iterdir() if not p.name.startswith(".")]
    (stage1_dir,) = [p for p in (store / "shape_stage1").iterdir() if not p.name.startswith(".")]
    stage1 = load_stage1_artifact(stage1_dir)
    built = load_prototypes(artifact_dir)
    assert built.c_sem.shape == (10, 64, 16) and built.c_sem.dtype == torch.float32
    trained = {built.category_names[k] for k in built.trained_categories()}
    assert trained == {"box", "bottle", "cup"}
    for k in built.trained_categories():  # rows belong to the stage-1 points
        assert torch.equal(built.points[k], stage1.prototypes[k])
    assert torch.isfinite(built.points).all() and torch.isfinite(built.c_sem).all()
    assert built.token_type == "key"  # no pose section: the paper's key tokens
    assert built.stage1_hash == stage1_dir.name and built.encoder == "synthcat_parts"
    header = json.loads((artifact_dir / "prototypes.json").read_text())
    assert header["instance_counts"] == {
        n: (2 if n in trained else 0) for n in built.category_names
    }
    assert (artifact_dir / "viz" / "cup.ply").is_file() and (
        artifact_dir / "viz" / "cup.png"
    ).is_file()
    # frames agree: each (roughly fitted) stage-1 reconstruction lies near its lifted surface
    for name in trained:
        assert header["coverage"][name]["nearest_mean"] < 0.12, header["coverage"]
    record = json.loads((artifact_dir / "artifact.json").read_text())
    assert record["inputs"] == {"shape_stage1": stage1_dir.name}
    assert record["config"]["token_type"] == "key"
    capsys.readouterr()
    assert main(["fit", str(recipe)]) == 0
    assert capsys.readouterr().err.count("skipped") == 2
    # the verb runs the stages up to prototypes; --force rebuilds the prototypes only
    assert verb([str(recipe), "--force"]) == 0
    err = capsys.readouterr().err
    assert "[shape_stage1] skipped" in err and "[prototypes] running" in err
    assert torch.equal(load_prototypes(artifact_dir).c_sem, built.c_sem)  # deterministic


def test_token_type_and_encoder_are_part_of_the_artifact_hash(
    tmp_path: Path, synthcat_root: Path
) -> None:
    def digest(extra: str = "", overrides: tuple[str, ...] = ()) -> str:
        loaded = load_recipe(write_recipe(tmp_path, synthcat_root, extra), list(overrides))
        return Pipeline(loaded, log=lambda line: None).artifact_hash("prototypes")

    key = digest(POSE.format(fusion="gce_key"))
    value = digest(POSE.format(fusion="gce_value"))
    assert key != value
    assert key == digest()  # no pose section: key tokens, as gce_key declares
    assert value == digest(overrides=("prototypes.token_type=value",))
    assert digest(overrides=("prototypes.image_size=112",)) != key
    assert digest(overrides=("prototypes.image_encoder.seed=1",)) != key
    assert digest(overrides=("prototypes.visualise=false",)) == key  # not a c_sem change
    with pytest.raises(RecipeError, match="token type 'bogus'"):
        digest(overrides=("prototypes.token_type=bogus",))


def test_verb_needs_the_prototypes_stage(tmp_path: Path, synthcat_root: Path) -> None:
    recipe = write_recipe(tmp_path, synthcat_root)
    recipe.write_text(recipe.read_text().replace("[shape_stage1, prototypes]", "[shape_stage1]"))
    with pytest.raises(RecipeError, match="do not include 'prototypes'"):
        verb([str(recipe)])


def test_a_dataset_without_meshes_fails_before_stage1_trains(tmp_path: Path) -> None:
    recipe = tmp_path / "nocs.yaml"
    recipe.write_text(
        f"stages: [shape_stage1, prototypes]\npaths: {{runs: {tmp_path / 'runs'}}}\n"
        f"data: {{name: nocs, root: {tmp_path}}}\n"
        "prototypes: {image_encoder: {name: vit_demo}}\n"
    )
    with pytest.raises(DataError, match="no CAD meshes"):
        Pipeline(load_recipe(recipe), log=lambda line: None)
