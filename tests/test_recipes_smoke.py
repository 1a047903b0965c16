"""Every shipped recipe runs end to end at tiny size: ``gce fit RECIPE key=value...`` in-process.

The recipes keep their structure (stages, dataset reader, encoders, prior, fusion, protocol);
only sizes shrink, through the tiny presets composed on the command line as a user would
(``gce fit recipes/synthcat.yaml recipes/tiny.yaml``; ``tiny_baseline.yaml`` for fusion
``none``):

- ``housecat.yaml`` / ``agpose_housecat.yaml`` read SynthCat (it is written in the HouseCat6D
  layout) with random DINOv2 ViT-S/14 weights saved in the official checkpoint format;
- ``real275.yaml`` reads the REAL275 / CAMERA25 fixture (helpers/dataset_writers/nocs.py: model
  pickles, meshes, segmentation results) with its CAMERA + REAL mix;
- ``synthcat.yaml`` reads the session SynthCat (generation switched off);
- the trainer presets compose with ``synthcat.yaml``: ``cpu`` runs all four stages, the GPU
  presets (``gpu``, ``ddp``, ``slurm``, ``torchrun``) run where CUDA devices are visible and are
  validated otherwise; ``ddp_sim`` trains both trained shape stages in 2 processes (shape stage 2
  with per-category encoders, which needs ``find_unused_parameters``); its pose stage is
  tests/tasks/test_pose_ddp.py.
"""

from __future__ import annotations

import dataclasses
import json
import pickle
from pathlib import Path

import pytest
import torch

from gce.cli import main
from gce.config.recipe import load_recipe
from helpers.dataset_writers.nocs import write_nocs
from helpers.tiny_recipes import CPU

ROOT = Path(__file__).parents[1] / "recipes"
TINY = [str(ROOT / "tiny.yaml")]  # the tiny preset users extend (GCE fusion widths included)
TINY_BASELINE = [str(ROOT / "tiny_baseline.yaml")]  # the same without them (fusion 'none')
GPU_PRESETS = ("gpu", "ddp", "slurm", "torchrun")


@pytest.fixture(scope="module")
def dinov2_weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Random DINOv2 ViT-S/14 weights in the official ``dinov2_vits14_pretrain.pth`` format."""
    from gce.models.encoders.vit import VITS14, random_vit

    path = tmp_path_factory.mktemp("dinov2") / "dinov2_vits14_pretrain.pth"
    state = random_vit(VITS14, seed=0).state_dict()
    torch.save({**state, "mask_token": torch.zeros(1, VITS14.embed_dim)}, path)
    return path


@pytest.fixture(scope="module")
def nocs_root(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("nocs_recipe")
    return root, write_nocs(root)


def test_every_shipped_recipe_is_smoke_run_here() -> None:
    shipped = {p.relative_to(ROOT).as_posix() for p in ROOT.rglob("*.yaml")}
    recipes = {f"{name}.yaml" for name in ("housecat", "agpose_housecat", "real275", "synthcat")}
    presets = {f"trainer/{name}.yaml" for name in ("cpu", *GPU_PRESETS, "ddp_sim")}
    presets |= {"tiny.yaml", "tiny_baseline.yaml"}
    launchers = {"launcher/slurm.yaml"}  # test_shipped_launcher_preset_loads
    assert shipped == recipes | presets | launchers  # a new recipe needs its smoke test here


def test_shipped_launcher_preset_loads() -> None:
    from gce.experiments.slurm import SlurmConfig, load_preset

    preset = load_preset(ROOT / "launcher" / "slurm.yaml")
    assert preset == SlurmConfig()  # the file documents the defaults, value for value


def _fit(recipe: Path, runs: Path, overrides: list[str]) -> dict[str, Path]:
    """Run ``gce fit``; the artifact folder of every stage the recipe lists (newest if several)."""
    assert main(["fit", str(recipe), f"paths.runs={runs}", *overrides]) == 0
    stages = load_recipe(recipe, [f"paths.runs={runs}", *overrides]).recipe.stages
    found = {}
    for stage in stages:
        records = (runs / "artifacts" / stage).glob("[!.]*/artifact.json")
        found[stage] = max(records, key=lambda path: path.stat().st_mtime).parent
    return found


def _test_table(artifact: Path) -> dict[str, float]:
    metrics = json.loads((artifact / "test_metrics.json").read_text())
    assert "5deg2cm" in metrics and (artifact / "network.pt").is_file()
    return metrics


@pytest.mark.parametrize("name", ["housecat", "agpose_housecat"])
def test_housecat_recipes_run_every_stage(
    name: str,
    tmp_path: Path,
    synthcat_root: Path,
    dinov2_weights: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("GCE_DINOV2_WEIGHTS", str(dinov2_weights))
    tiny = TINY if name == "housecat" else TINY_BASELINE
    overrides = [*CPU, *tiny, f"data.root={synthcat_root}"]
    artifacts = _fit(ROOT / f"{name}.yaml", tmp_path / "runs", overrides)
    expected = (
        ["pose"]
        if name == "agpose_housecat"
        else [
            "shape_stage1",
            "prototypes",
            "shape_stage2",
            "pose",
        ]
    )
    assert list(artifacts) == expected
    _test_table(artifacts["pose"])
    results = sorted((artifacts["pose"] / "results").rglob("*.pkl"))
    assert results and all(p.parent.name.startswith("test_scene") for p in results)


def test_real275_recipe_runs_every_stage_on_nocs(
    tmp_path: Path,
    nocs_root: tuple[Path, dict],
    dinov2_weights: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    root, truth = nocs_root
    monkeypatch.setenv("GCE_DINOV2_WEIGHTS", str(dinov2_weights))
    overrides = [
        *CPU,
        *TINY,
        f"data.root={root}",
        "data.mix=[2, 2]",
        "data.batches_per_epoch=2",
        "shape_stage2.batch_size=2",
    ]
    artifacts = _fit(ROOT / "real275.yaml", tmp_path / "runs", overrides)
    assert list(artifacts) == ["shape_stage1", "prototypes", "shape_stage2", "pose"]
    _test_table(artifacts["pose"])
    # REAL275 result files carry the benchmark's mug handle visibility (hidden in frame 1)
    results = sorted((artifacts["pose"] / "results").rglob("*.pkl"))
    assert [p.stem for p in results] == ["0000", "0001"]
    for path in results:
        with open(path, "rb") as f:
            result = pickle.load(f)
        key = f"real/test/scene_1/{path.stem}"
        expected = truth[key]["handle_visibility"].tolist()
        assert result["gt_handle_visibility"].tolist() == expected


SYNTHCAT = [*TINY, "data.generate=null"]


@pytest.fixture(scope="module")
def synthcat_runs(tmp_path_factory: pytest.TempPathFactory, synthcat_root: Path) -> Path:
    """``synthcat.yaml`` fitted once at tiny size; the runs folder (shared artifact store)."""
    runs = tmp_path_factory.mktemp("synthcat_recipe") / "runs"
    artifacts = _fit(ROOT / "synthcat.yaml", runs, [*SYNTHCAT, f"data.root={synthcat_root}"])
    assert list(artifacts) == ["shape_stage1", "prototypes", "shape_stage2", "pose"]
    _test_table(artifacts["pose"])
    return runs


def test_synthcat_recipe_runs_every_stage(synthcat_runs: Path) -> None:
    store = synthcat_runs / "artifacts"
    assert sorted(p.name for p in store.iterdir()) == sorted(
        ["shape_stage1", "prototypes", "shape_stage2", "pose"]
    )


def _with_preset(tmp_path: Path, preset: str) -> Path:
    recipe = tmp_path / f"synthcat_{preset}.yaml"
    recipe.write_text(f"extends: [{ROOT / 'synthcat.yaml'}, {ROOT / 'trainer' / preset}.yaml]\n")
    return recipe


@pytest.mark.parametrize("preset", ["cpu", *GPU_PRESETS])
def test_trainer_presets_compose_with_synthcat(
    preset: str, tmp_path: Path, synthcat_root: Path
) -> None:
    recipe = _with_preset(tmp_path, preset)
    trainer = load_recipe(recipe).recipe.trainer
    reference = load_recipe(ROOT / "trainer" / f"{preset}.yaml").recipe.trainer
    assert trainer == reference  # the preset decides every trainer key
    if preset == "cpu":  # synthcat.yaml itself extends trainer/cpu.yaml: the same recipe
        composed = load_recipe(recipe).recipe
        assert (
            dataclasses.replace(composed, name="synthcat")
            == load_recipe(ROOT / "synthcat.yaml").recipe
        )
        return  # and test_synthcat_recipe_runs_every_stage runs it
    if not torch.cuda.is_available():
        pytest.skip("GPU preset: validated; it runs where CUDA devices are visible")
    overrides = [*SYNTHCAT, f"data.root={synthcat_root}"]
    artifacts = _fit(recipe, tmp_path / "runs", overrides)
    _test_table(artifacts["pose"])


def test_ddp_sim_preset_trains_shape_stage2_in_two_processes(
    tmp_path: Path, synthcat_root: Path, synthcat_runs: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    recipe = _with_preset(tmp_path, "ddp_sim")
    assert load_recipe(recipe).recipe.trainer.strategy == "ddp_spawn"
    overrides = [
        *SYNTHCAT,
        f"data.root={synthcat_root}",
        "stages=[shape_stage1, shape_stage2]",
        "shape_stage2.shared_encoder=false",  # per-category encoders: unused ones per batch
        "shape_stage2.batch_size=2",
    ]
    capsys.readouterr()
    artifacts = _fit(recipe, synthcat_runs, overrides)  # stage 1 is reused (trainer-independent)
    assert "[shape_stage1] skipped" in capsys.readouterr().err
    from gce.ssr.stage2_artifact import load_stage2_artifact

    regressor = load_stage2_artifact(artifacts["shape_stage2"]).regressor
    assert not regressor.shared_encoder and len(regressor.encoders) == 10  # HouseCat6D classes
