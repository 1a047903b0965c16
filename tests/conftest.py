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
