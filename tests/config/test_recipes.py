"""Every recipe shipped in recipes/ parses and validates (both phases)."""

from __future__ import annotations

from pathlib import Path

import pytest

from gce.config.recipe import load_recipe

ROOT = Path(__file__).parents[2] / "recipes"
RECIPES = sorted(
    p
    for p in ROOT.rglob("*.yaml")
    if p.parent.name != "launcher"  # sweep launcher presets, not recipes (test_recipes_smoke)
)
PRESETS = {"tiny.yaml": "synthcat.yaml", "tiny_baseline.yaml": "agpose_housecat.yaml"}
"""Presets that complete no recipe alone -> the main recipe they are checked with."""


def test_recipes_are_shipped() -> None:
    assert RECIPES


@pytest.mark.parametrize("path", RECIPES, ids=lambda p: str(p.relative_to(p.parents[1])))
def test_recipe_validates(path: Path) -> None:
    if path.name in PRESETS:  # a preset composes after a main recipe: checked that way
        main = ROOT / PRESETS[path.name]
        loaded = load_recipe(main, [str(path)])
        assert loaded.recipe.name == main.stem and loaded.recipe.pose.network.feature_dim == 32
        return
    loaded = load_recipe(path)
    assert loaded.recipe.name == path.stem


def test_tiny_preset_composed_on_the_command_line_equals_extends(tmp_path: Path) -> None:
    composed = tmp_path / "synthcat.yaml"
    composed.write_text(f"extends: [{ROOT / 'synthcat.yaml'}, {ROOT / 'tiny.yaml'}]\n")
    by_extends = load_recipe(composed).recipe
    by_argument = load_recipe(ROOT / "synthcat.yaml", [str(ROOT / "tiny.yaml")]).recipe
    assert by_argument == by_extends
    assert by_argument.shape_stage1.epochs == 2 and by_argument.pose.fusion.config.num_heads == 2
    later = load_recipe(ROOT / "synthcat.yaml", [str(ROOT / "tiny.yaml"), "pose.epochs=3"])
    assert later.recipe.pose.epochs == 3  # overrides after the preset win


def test_distributed_presets_read_the_launcher_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    root = Path(__file__).parents[2] / "recipes" / "trainer"
    monkeypatch.setenv("SLURM_NNODES", "4")
    monkeypatch.setenv("SLURM_NTASKS_PER_NODE", "8")
    slurm = load_recipe(root / "slurm.yaml").recipe.trainer
    assert (slurm.num_nodes, slurm.devices, slurm.strategy) == (4, 8, "ddp")
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "2")
    assert load_recipe(root / "torchrun.yaml").recipe.trainer.devices == 2
    sim = load_recipe(root / "ddp_sim.yaml").recipe.trainer
    assert (sim.accelerator, sim.devices, sim.strategy) == ("cpu", 2, "ddp_spawn")
