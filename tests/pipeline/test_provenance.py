"""The code a stage runs is part of its artifact hash: plugin versions and gce's stage version."""

from __future__ import annotations

import json
from importlib.metadata import EntryPoint
from pathlib import Path

import pytest

from gce import registry
from gce.config import recipe as recipe_module
from gce.config.recipe import load_recipe
from gce.pipeline import runner as pipeline
from gce.pipeline.provenance import editable_source_hash
from helpers import fake_stages

POINTS = "helpers.fake_plugins:FakePointEncoder"


def _registry(points_distribution: str, points_version: str, gce_version: str = "0.1.0"):
    """The fake plugins, the point encoder shipped by ``points_distribution``."""
    entries = [
        (
            EntryPoint("fake_fusion", "helpers.fake_plugins:FakeFusion", "gce.fusions"),
            "gce",
            gce_version,
        ),
        (
            EntryPoint("fake_prior", "helpers.fake_plugins:FakePrior", "gce.priors"),
            "gce",
            gce_version,
        ),
        (EntryPoint("fake_points", POINTS, "gce.encoders"), points_distribution, points_version),
    ]
    return registry.Registry(entries=entries, autoload=True)


def _fit(recipe: Path, monkeypatch: pytest.MonkeyPatch, fake: registry.Registry):
    monkeypatch.setattr(recipe_module, "get_registry", lambda enabled=(): fake)
    return pipeline.Pipeline(load_recipe(recipe), lambda line: None).run()


def _runs(log: Path) -> list[str]:
    return log.read_text().split()


def test_bumping_a_plugin_retrains_only_the_stages_that_use_it(
    fake_stage_recipe, monkeypatch: pytest.MonkeyPatch
) -> None:
    recipe, _, log = fake_stage_recipe
    first = _fit(recipe, monkeypatch, _registry("gce-points", "1.0"))
    assert _runs(log) == ["shape_stage1", "pose"]
    pose = first[1].artifact.record()
    assert {
        "component": "gce.encoders/fake_points",
        "distribution": "gce-points",
        "version": "1.0",
    } in pose["plugins"]
    assert first[0].artifact.record()["plugins"] == []  # stage 1 runs no component here

    again = _fit(recipe, monkeypatch, _registry("gce-points", "1.0"))
    assert [r.skipped for r in again] == [True, True]

    bumped = _fit(recipe, monkeypatch, _registry("gce-points", "1.1"))
    assert [r.skipped for r in bumped] == [True, False]  # pose uses the point encoder
    assert _runs(log) == ["shape_stage1", "pose", "pose"]
    assert bumped[1].artifact.hash != first[1].artifact.hash
    versions = {p["component"]: p["version"] for p in bumped[1].artifact.record()["plugins"]}
    assert versions["gce.encoders/fake_points"] == "1.1"


def test_another_distribution_of_the_same_name_retrains(
    fake_stage_recipe, monkeypatch: pytest.MonkeyPatch
) -> None:
    recipe, _, _ = fake_stage_recipe
    first = _fit(recipe, monkeypatch, _registry("gce-points", "1.0"))
    other = _fit(recipe, monkeypatch, _registry("their-points", "1.0"))
    assert [r.skipped for r in other] == [True, False]
    assert other[1].artifact.hash != first[1].artifact.hash


def test_a_gce_release_keeps_artifacts_its_stage_versions_keep(
    fake_stage_recipe, monkeypatch: pytest.MonkeyPatch
) -> None:
    recipe, _, log = fake_stage_recipe
    _fit(recipe, monkeypatch, _registry("gce", "0.1.0"))
    later = _fit(recipe, monkeypatch, _registry("gce", "0.2.0", gce_version="0.2.0"))
    assert [r.skipped for r in later] == [True, True]  # built-ins: the stage version decides
    monkeypatch.setattr(fake_stages.FakeStage1, "code_version", 2)
    changed = _fit(recipe, monkeypatch, _registry("gce", "0.2.0", gce_version="0.2.0"))
    assert [r.skipped for r in changed] == [False, False]  # stage 1 and what consumes it
    assert changed[0].artifact.record()["code_version"] == 2
    assert _runs(log) == ["shape_stage1", "pose", "shape_stage1", "pose"]


def test_editable_source_hash_follows_the_plugin_source(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    package = tmp_path / "gce_editable_probe"
    package.mkdir()
    (package / "__init__.py").write_text("VALUE = 1\n")
    (package / "data.bin").write_bytes(b"not source")
    monkeypatch.syspath_prepend(str(tmp_path))
    first = editable_source_hash("gce_editable_probe.model:Thing")
    editable_source_hash.cache_clear()
    (package / "data.bin").write_bytes(b"still not source")
    assert editable_source_hash("gce_editable_probe.model:Thing") == first
    editable_source_hash.cache_clear()
    (package / "__init__.py").write_text("VALUE = 2\n")
    assert editable_source_hash("gce_editable_probe.model:Thing") != first
    editable_source_hash.cache_clear()
    assert editable_source_hash("no_such_top_level_module_here:X") is None
    assert json.dumps(first)  # a plain hex string for artifact.json
