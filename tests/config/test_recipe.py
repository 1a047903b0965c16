"""Recipes: extends, interpolation, overrides before validation, two-phase errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from gce.config.recipe import ComponentSpec, load_recipe
from gce.errors import RecipeError

POSE = """
pose:
  image_encoder: {name: fake_points}
  point_encoder: {name: fake_points, out_dim: 6}
  prior: {name: fake_prior}
  fusion: {name: fake_fusion, feature_dim: 16, dropout: 0.5}
  network: {feature_dim: 16, image_feature_dim: 10}
"""


def write(directory: Path, name: str, text: str) -> Path:
    path = directory / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


@pytest.fixture
def base(tmp_path: Path) -> Path:
    return write(tmp_path, "bases/base.yaml", "seed: 7\ndescription: base\n" + POSE)


def test_extends_composes_in_order_later_keys_win(
    tmp_path: Path, base: Path, fake_registry
) -> None:
    write(tmp_path, "bases/mid.yaml", "extends: base.yaml\ndescription: mid\npose: {epochs: 3}\n")
    child = write(
        tmp_path,
        "child.yaml",
        "extends: [bases/mid.yaml]\npose:\n  fusion: {name: fake_fusion, heads: 4}\n",
    )
    loaded = load_recipe(child)
    recipe = loaded.recipe
    assert recipe.name == "child" and recipe.seed == 7 and recipe.description == "mid"
    assert recipe.pose.epochs == 3
    assert isinstance(recipe.pose.fusion, ComponentSpec)
    # merged nodes: feature_dim from the base, heads from the child
    assert (recipe.pose.fusion.config.feature_dim, recipe.pose.fusion.config.heads) == (16, 4)


def test_interpolation_and_environment(
    tmp_path: Path, fake_registry, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("GCE_TEST_RUNS", "/tmp/gce-runs")
    path = write(
        tmp_path,
        "r.yaml",
        "seed: 3\npaths:\n  runs: ${oc.env:GCE_TEST_RUNS,runs}\n"
        "  artifacts: ${oc.env:GCE_UNSET_VAR,store}\n" + POSE + "  seed: ${seed}\n",
    )
    recipe = load_recipe(path).recipe
    assert recipe.paths.runs == "/tmp/gce-runs" and recipe.paths.artifacts == "store"
    assert recipe.pose.seed == 3


def test_overrides_apply_before_validation(base: Path, fake_registry) -> None:
    loaded = load_recipe(
        base,
        ["pose.epochs=5", "pose.fusion.mode=mul", "tracking.wandb=true", "trainer.devices=[0,1]"],
    )
    assert loaded.recipe.pose.epochs == 5
    assert loaded.recipe.pose.fusion.config.mode == "mul"
    assert loaded.recipe.tracking.wandb is True and loaded.recipe.trainer.devices == [0, 1]


def test_bad_override_syntax(base: Path, fake_registry) -> None:
    with pytest.raises(RecipeError, match="not of the form key=value"):
        load_recipe(base, ["pose.epochs"])


def test_a_yaml_argument_is_a_preset_merged_in_place(
    tmp_path: Path, base: Path, fake_registry
) -> None:
    preset = write(tmp_path, "presets/short.yaml", "extends: shorter.yaml\npose: {epochs: 2}\n")
    write(tmp_path, "presets/shorter.yaml", "pose: {epochs: 1, seed: 4}\n")
    loaded = load_recipe(base, ["pose.epochs=9", str(preset)])
    assert (loaded.recipe.pose.epochs, loaded.recipe.pose.seed) == (2, 4)  # preset wins later
    assert load_recipe(base, [str(preset), "pose.epochs=9"]).recipe.pose.epochs == 9
    with pytest.raises(RecipeError, match=r"nowhere\.yaml not found"):
        load_recipe(base, [str(tmp_path / "nowhere.yaml")])


def test_unknown_key_names_path_file_and_suggestion(
    tmp_path: Path, base: Path, fake_registry
) -> None:
    child = write(tmp_path, "child.yaml", "extends: bases/base.yaml\ntrainer: {max_epoch: 3}\n")
    with pytest.raises(RecipeError) as excinfo:
        load_recipe(child, ["pose.epoch=4"])
    message = str(excinfo.value)
    assert "trainer.max_epoch (from" in message and "child.yaml" in message
    assert "pose.epoch (from command line): unknown key. Did you mean 'epochs'?" in message


def test_wrong_type_names_path(base: Path, fake_registry) -> None:
    with pytest.raises(
        RecipeError,
        match=r"pose\.epochs \(from command line\): expected "
        r"integer, got 'many'",
    ):
        load_recipe(base, ["pose.epochs=many"])


def test_unknown_plugin_suggests_nearest(base: Path, fake_registry) -> None:
    with pytest.raises(RecipeError) as excinfo:
        load_recipe(base, ["pose.fusion.name=fake_fuson"])
    message = str(excinfo.value)
    assert "pose.fusion" in message and "Did you mean 'fake_fusion'" in message


def test_plugin_parameter_errors_are_checked_against_its_config(base: Path, fake_registry) -> None:
    with pytest.raises(RecipeError) as excinfo:
        load_recipe(
            base, ["pose.fusion.head=2", "pose.fusion.dropout=high", "pose.fusion.widths=[1,x]"]
        )
    message = str(excinfo.value)
    assert "pose.fusion.head (from command line): unknown key. Did you mean 'heads'?" in message
    assert "pose.fusion.dropout (from command line): expected number" in message
    assert "pose.fusion.widths[1]" in message


def test_broken_plugin_is_reported_with_distribution(base: Path, fake_registry) -> None:
    with pytest.raises(RecipeError) as excinfo:
        load_recipe(base, ["pose.fusion.name=broken"])
    assert "gce-broken" in str(excinfo.value) and "libfancy.so" in str(excinfo.value)


def test_missing_base_and_cycles(tmp_path: Path, fake_registry) -> None:
    missing = write(tmp_path, "m.yaml", "extends: nowhere.yaml\n")
    with pytest.raises(RecipeError, match=r"nowhere\.yaml not found"):
        load_recipe(missing)
    write(tmp_path, "a.yaml", "extends: b.yaml\n")
    write(tmp_path, "b.yaml", "extends: a.yaml\n")
    with pytest.raises(RecipeError, match="cycle"):
        load_recipe(tmp_path / "a.yaml")


def test_unresolvable_interpolation(tmp_path: Path, fake_registry) -> None:
    path = write(tmp_path, "r.yaml", "description: ${nothing.here}\n")
    with pytest.raises(RecipeError, match="cannot resolve an interpolation"):
        load_recipe(path)


def test_stage_order_is_checked(tmp_path: Path, fake_registry) -> None:
    path = write(tmp_path, "r.yaml", "stages: [pose, shape_stage1]\n")
    with pytest.raises(RecipeError, match="pipeline order"):
        load_recipe(path)


def test_unknown_plugin_distribution(tmp_path: Path, fake_registry) -> None:
    path = write(tmp_path, "r.yaml", "plugins: [gce-no-such-plugin]\n")
    with pytest.raises(RecipeError, match="'gce-no-such-plugin' is not installed"):
        load_recipe(path)


def test_saved_recipe_reloads_to_the_same_recipe(tmp_path: Path, base: Path, fake_registry) -> None:
    loaded = load_recipe(base, ["pose.epochs=2"])
    saved = loaded.save(tmp_path / "run")
    text = saved.read_text()
    assert "# plugin pose.fusion: gce.fusions/fake_fusion from built-in" in text
    assert load_recipe(saved).recipe.pose == loaded.recipe.pose


def test_delete_then_replace_a_node(base: Path, fake_registry) -> None:
    loaded = load_recipe(
        base, ["~pose.fusion", "pose.fusion={name: fake_fusion, heads: 3, feature_dim: 16}"]
    )
    assert loaded.recipe.pose.fusion.config.dropout == 0.0  # the base's 0.5 is gone
    assert loaded.recipe.pose.fusion.config.heads == 3
    with pytest.raises(RecipeError, match=r"no key 'pose\.nothing' to delete"):
        load_recipe(base, ["~pose.nothing"])
