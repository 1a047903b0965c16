"""Suite-wide fixtures: no network tracking, a registry of fake plugins for recipe tests."""

from __future__ import annotations

import os
import sys
from importlib.metadata import EntryPoint
from pathlib import Path

import pytest

os.environ.setdefault("WANDB_MODE", "disabled")
sys.path.insert(0, str(Path(__file__).parent))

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
    from gce import recipe, registry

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
