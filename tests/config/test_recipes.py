"""Every recipe shipped in recipes/ parses and validates (both phases)."""

from __future__ import annotations

from pathlib import Path

import pytest

from gce.config.recipe import load_recipe

RECIPES = sorted(
    p
    for p in (Path(__file__).parents[2] / "recipes").rglob("*.yaml")
    if p.parent.name != "launcher"  # sweep launcher presets, not recipes (test_recipes_smoke)
)


def test_recipes_are_shipped() -> None:
    assert RECIPES


@pytest.mark.parametrize("path", RECIPES, ids=lambda p: str(p.relative_to(p.parents[1])))
def test_recipe_validates(path: Path) -> None:
    loaded = load_recipe(path)
    assert loaded.recipe.name == path.stem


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
