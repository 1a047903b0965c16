"""``gce plugins`` and recipes when two distributions register one name."""

from __future__ import annotations

from importlib.metadata import EntryPoint
from pathlib import Path

import pytest

from gce import registry
from gce.cli import main
from gce.commands import plugins as plugins_command
from gce.config import recipe as recipe_module
from gce.config.recipe import load_recipe

ENTRIES = [
    (EntryPoint("fake_fusion", "helpers.fake_plugins:FakeFusion", "gce.fusions"), "gce", "0.1.0"),
    (EntryPoint("fake_fusion", "helpers.fake_specs:LIGHT", "gce.fusions"), "pkg-b", "2.0"),
    (EntryPoint("other", "helpers.fake_plugins:FakeFusion", "gce.fusions"), "gce", "0.1.0"),
    (
        EntryPoint("fake_points", "helpers.fake_plugins:FakePointEncoder", "gce.encoders"),
        "gce",
        "0.1.0",
    ),
    (EntryPoint("fake_prior", "helpers.fake_plugins:FakePrior", "gce.priors"), "gce", "0.1.0"),
    (EntryPoint("future", "helpers.fake_specs:FUTURE", "gce.priors"), "pkg-c", "1.0"),
]
RECIPE = """
pose:
  image_encoder: {{name: fake_points}}
  point_encoder: {{name: fake_points, out_dim: 8}}
  prior: {{name: fake_prior}}
  fusion: {fusion}
  network: {{feature_dim: 16, image_feature_dim: 8}}
"""


@pytest.fixture
def clash(monkeypatch: pytest.MonkeyPatch) -> registry.Registry:
    fake = registry.Registry(entries=ENTRIES, autoload=True)
    monkeypatch.setattr(recipe_module, "get_registry", lambda enabled=(): fake)
    monkeypatch.setattr(plugins_command, "get_registry", lambda enabled=(): fake)
    return fake


def test_plugins_lists_both_providers_and_explains_the_refused_one(
    clash: registry.Registry, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["plugins"]) == 2  # the plugin built for API 2 is refused, the table printed
    out, err = capsys.readouterr()
    rows = [line for line in out.splitlines() if "fake_fusion" in line]
    assert len(rows) == 2 and "gce " in rows[0] and "pkg-b" in rows[1]
    assert "distribution: gce" in rows[0] and "distribution: pkg-b" in rows[1]
    assert "future" in out and "not loadable" in out
    assert "'future'" in err and "built for gce plugin API >=2,<3" in err


def test_a_clash_affects_only_recipes_that_use_the_name(
    clash: registry.Registry, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    unaffected = tmp_path / "other.yaml"
    unaffected.write_text(RECIPE.format(fusion="{name: other, feature_dim: 16}"))
    assert load_recipe(unaffected).recipe.pose.fusion.name == "other"

    ambiguous = tmp_path / "ambiguous.yaml"
    ambiguous.write_text(RECIPE.format(fusion="{name: fake_fusion, feature_dim: 16}"))
    assert main(["config", str(ambiguous)]) == 2
    err = capsys.readouterr().err
    assert "pose.fusion: the name 'fake_fusion' in group 'gce.fusions' is registered by 2" in err
    assert "'pose.fusion.distribution'" in err


def test_distribution_key_chooses_and_survives_the_saved_recipe(
    clash: registry.Registry, tmp_path: Path
) -> None:
    chosen = tmp_path / "chosen.yaml"
    chosen.write_text(
        RECIPE.format(
            fusion="{name: fake_fusion, distribution: pkg-b, feature_dim: 16, context: 0}"
        )
    )
    loaded = load_recipe(chosen)
    fusion = loaded.recipe.pose.fusion
    assert (fusion.distribution, type(fusion.config).__name__) == ("pkg-b", "LightConfig")
    assert fusion.node()["distribution"] == "pkg-b"
    saved = loaded.save(tmp_path / "run")
    assert "pose.fusion: gce.fusions/fake_fusion from pkg-b 2.0" in saved.read_text()
    assert load_recipe(saved).recipe.pose == loaded.recipe.pose
