"""Suite-wide fixtures: no network tracking, a registry of fake plugins for recipe tests."""

from __future__ import annotations

import os
import sys
from importlib.metadata import EntryPoint
from pathlib import Path

import pytest

os.environ.setdefault("WANDB_MODE", "disabled")
sys.path.insert(0, str(Path(__file__).parent))

pytest_plugins = ["helpers.dataset_fixtures"]

FAKE_ENTRIES = [
    (EntryPoint("fake_fusion", "helpers.fake_plugins:FakeFusion", "gce.fusions"), "gce", "0.1.0"),
    (
        EntryPoint("fake_points", "helpers.fake_plugins:FakePointEncoder", "gce.encoders"),
        "gce",
        "0.1.0",
    ),
    (EntryPoint("fake_prior", "helpers.fake_plugins:FakePrior", "gce.priors"), "gce", "0.1.0"),
    (EntryPoint("broken", "helpers.broken_plugin:Thing", "gce.fusions"), "gce-broken", "9.9"),
]


@pytest.fixture
def fake_registry(monkeypatch: pytest.MonkeyPatch):
    """Make recipe validation use a registry of the fake plugins above."""
    from gce import registry
    from gce.config import recipe

    fake = registry.Registry(entries=FAKE_ENTRIES, autoload=True)
    monkeypatch.setattr(recipe, "get_registry", lambda enabled=(): fake)
    return fake


@pytest.fixture(scope="session")
def synthcat_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny SynthCat dataset (3 categories, 160x120 frames), generated once per session."""
    from gce.data.synthcat import generate

    root = tmp_path_factory.mktemp("synthcat")
    generate(
        root,
        scenes=2,
        frames_per_scene=3,
        instances_per_category=2,
        heldout_per_category=1,
        seed=0,
        size=(160, 120),
        workers=0,
        categories=["box", "bottle", "cup"],
        val_scenes=1,
        test_scenes=1,
        objects_per_scene=(3, 4),
    )
    return root


@pytest.fixture
def fake_stage_recipe(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, fake_registry):
    """A recipe over the two counting fake stages (shape_stage1 -> pose) of helpers.fake_stages.

    Returns:
        ``(recipe path, data folder, run log)``: the fake stages append their name to the log
        each time they run.
    """
    from gce.pipeline import runner as pipeline
    from helpers import fake_stages

    monkeypatch.setattr(
        pipeline,
        "STAGES",
        {
            "shape_stage1": "helpers.fake_stages:FakeStage1",
            "pose": "helpers.fake_stages:FakePose",
        },
    )
    data = tmp_path / "data"
    data.mkdir()
    (data / "a.txt").write_text("x")
    monkeypatch.setitem(fake_stages.DATA, "root", data)
    monkeypatch.setitem(fake_stages.DATA, "fail", set())
    monkeypatch.setitem(fake_stages.DATA, "interrupt", set())
    monkeypatch.setitem(fake_stages.DATA, "block", set())
    recipe = tmp_path / "fake.yaml"
    recipe.write_text(
        f"stages: [shape_stage1, pose]\npaths: {{runs: {tmp_path / 'runs'}}}\n"
        "shape_stage1: {seed: 11}\n"
        "pose:\n  seed: 5\n  image_encoder: {name: fake_points}\n"
        "  point_encoder: {name: fake_points}\n  prior: {name: fake_prior}\n"
        "  fusion: {name: fake_fusion}\n"
        "  network: {feature_dim: 8, image_feature_dim: 4}\n"  # the fakes' widths: 4 + 4, 8
    )
    return recipe, data, tmp_path / "runs.log"
