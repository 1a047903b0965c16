"""Recipe ranges: every numeric recipe field is range-checked at validation, key and range named.

``pose.epochs=-1`` used to validate and train forever (Lightning reads -1 as unlimited);
``data.batch_size=0`` or ``trainer.devices=0`` failed with a traceback deep in torch or
Lightning. The guard of the whole class is
:func:`test_every_numeric_field_of_every_builtin_config_declares_its_range`: a new numeric
field without a declared range fails it.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from pathlib import Path
from typing import Any, Union

import pytest

from gce.cli import main
from gce.config.network import NetworkConfig
from gce.config.recipe_schema import Recipe
from gce.config.schema import Range, field_range, validate_dataclass
from gce.errors import RecipeError
from gce.registry import BUILTIN_DISTRIBUTION, GROUPS, get_registry
from helpers.tiny_recipes import TINY_POSE

# (override, key path named in the message, allowed range named in the message)
OUT_OF_RANGE = [
    ("pose.epochs=-1", "pose.epochs", "must be >= 0"),
    ("data.num_points=0", "data.num_points", "must be >= 1"),
    ("data.batch_size=0", "data.batch_size", "must be >= 1"),
    ("data.eval_batch_size=-3", "data.eval_batch_size", "must be >= 1"),
    ("data.num_workers=-1", "data.num_workers", "must be >= 0"),
    ("trainer.devices=0", "trainer.devices", "a count >= 1, -1 (every device)"),
    ("trainer.devices=[]", "trainer.devices", "distinct device indices >= 0"),
    ("trainer.limit_train_batches=1.5", "trainer.limit_train_batches", "a fraction in [0, 1]"),
    ("pose.optimizer.max_lr=0", "pose.optimizer.max_lr", "must be > 0"),
    ("pose.optimizer.base_lr=.nan", "pose.optimizer.base_lr", "must be > 0"),
    ("pose.optimizer.base_lr=.inf", "pose.optimizer.base_lr", "must be > 0"),
    ("data.augment_train.sharpen_p=1.5", "data.augment_train.sharpen_p", "must be in [0, 1]"),
    ("data.augment_train.color_jitter=[0.4,0.4,0.4,0.9]", "color_jitter", "hue (last) <= 0.5"),
    ("data.augment_train.scale_range=[0,1.2]", "data.augment_train.scale_range[0]", "> 0"),
    ("pose.network.num_keypoints=0", "pose.network.num_keypoints", "must be >= 1"),
    ("pose.network.gafa_neighbours=[4,0]", "pose.network.gafa_neighbours[1]", ">= 1"),
    ("pose.loss.weights={nocs: -1}", "pose.loss.weights.nocs", "must be >= 0"),
    ("pose.point_encoder.radii=[[0.05,-0.1],[0.1,0.2]]", "point_encoder.radii[0][1]", "> 0"),
    ("pose.image_encoder.num_heads=0", "pose.image_encoder.num_heads", "must be >= 1"),
    ("pose.val_every_n_epochs=0", "pose.val_every_n_epochs", "must be >= 1"),
    ("trainer.num_sanity_val_steps=-2", "trainer.num_sanity_val_steps", ">= 0 or -1"),
    ("seed=-1", "seed", "must be >= 0"),
    ("trainer.precision=banana", "trainer.precision", "not a Lightning precision"),
    ("prototypes.device=gpu0", "prototypes.device", "not a torch device name"),
]


@pytest.fixture
def tiny_recipe(tmp_path: Path) -> Path:
    path = tmp_path / "tiny.yaml"
    path.write_text(TINY_POSE.format(runs=tmp_path / "runs", root=tmp_path / "data"))
    return path


@pytest.mark.parametrize(
    ("override", "key", "allowed"), OUT_OF_RANGE, ids=[c[0] for c in OUT_OF_RANGE]
)
def test_out_of_range_value_stops_gce_fit_naming_key_value_and_range(
    override: str,
    key: str,
    allowed: str,
    tiny_recipe: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    capsys.readouterr()
    assert main(["fit", str(tiny_recipe), override]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("error: ") == 1
    assert key in err and allowed in err, err
    assert "(from command line)" in err
    assert not (tiny_recipe.parent / "runs").exists()  # nothing ran, nothing was written


def test_a_range_error_in_the_file_names_the_file(
    tiny_recipe: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    tiny_recipe.write_text(tiny_recipe.read_text().replace("  epochs: 2\n", "  epochs: -1\n"))
    assert main(["config", str(tiny_recipe)]) == 2
    err = capsys.readouterr().err
    assert f"pose.epochs (from {tiny_recipe}): -1 is out of range: must be >= 0" in err


def test_every_problem_is_reported_at_once(
    tiny_recipe: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    overrides = ["pose.optimizer.max_lr=0", "pose.epochs=-1", "trainer.devices=0"]
    assert main(["config", str(tiny_recipe), *overrides]) == 2
    err = capsys.readouterr().err
    assert "3 problems" in err
    assert all(key in err for key in ("pose.optimizer.max_lr", "pose.epochs", "trainer.devices"))


@pytest.mark.parametrize(
    "override",
    [
        "pose.epochs=0",
        "trainer.devices=-1",
        "trainer.devices=[0,1]",
        "trainer.devices='0,1'",
        "trainer.limit_train_batches=0.25",
        "trainer.limit_train_batches=3",
        "data.augment_train.sharpen_p=1.0",
        "data.num_workers=0",
        "trainer.num_sanity_val_steps=-1",
    ],
)
def test_boundary_values_are_accepted(override: str, tiny_recipe: Path) -> None:
    assert main(["config", str(tiny_recipe), override]) == 0


# --------------------------------------------------------------------------- the mechanism
@dataclasses.dataclass
class PluginConfig:
    """A third-party plugin's config using the documented metadata forms."""

    width: int = dataclasses.field(default=8, metadata={"range": (1, None)})
    ratio: float = dataclasses.field(default=0.5, metadata={"range": Range(0, 1, high_open=True)})
    sizes: tuple[int, ...] = dataclasses.field(default=(1, 2), metadata={"range": (1, 64)})


def test_plugin_configs_get_ranges_from_plain_field_metadata() -> None:
    assert validate_dataclass(PluginConfig, {"width": 3}).width == 3
    with pytest.raises(RecipeError) as caught:
        validate_dataclass(PluginConfig, {"width": 0, "ratio": 1.0, "sizes": [3, 65]}, "fusion")
    message = str(caught.value)
    assert "fusion.width: 0 is out of range: must be >= 1" in message
    assert "fusion.ratio: 1.0 is out of range: must be in [0, 1)" in message
    assert "fusion.sizes[1]: 65 is out of range: must be in [1, 64]" in message


def test_configs_built_directly_check_their_ranges_too() -> None:
    with pytest.raises(ValueError, match=r"num_keypoints: 0 is out of range: must be >= 1"):
        NetworkConfig(num_keypoints=0)


# --------------------------------------------------------------------------- the class guard
_UNRANGED = {
    # numbers whose whole domain is valid
    "PrototypesConfig.light_position",  # a point in space
    "NetworkConfig.image_projection_order",
}


def _numeric(tp: Any) -> bool:
    """Whether a type holds numbers (int / float, possibly inside unions and containers)."""
    if tp in (int, float):
        return True
    origin = typing.get_origin(tp)
    if origin in (Union, types.UnionType, list, tuple, dict):
        return any(_numeric(arg) for arg in typing.get_args(tp) if arg is not Ellipsis)
    return False


def _dataclasses_in(tp: Any) -> list[type]:
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return [tp]
    return [c for arg in typing.get_args(tp) for c in _dataclasses_in(arg)]


def _all_configs() -> dict[str, type]:
    """Every config dataclass a recipe reaches: the skeleton and the built-in components."""
    registry = get_registry()
    roots = [Recipe]
    for group in GROUPS:
        for info in registry.infos(group):
            if info.distribution == BUILTIN_DISTRIBUTION:
                roots.append(registry.get(group, info.name).Config)
    found: dict[str, type] = {}
    while roots:
        cls = roots.pop()
        if cls.__qualname__ in found:
            continue
        found[cls.__qualname__] = cls
        hints = typing.get_type_hints(cls)
        for field in dataclasses.fields(cls):
            roots.extend(_dataclasses_in(hints[field.name]))
    return found


def test_every_numeric_field_of_every_builtin_config_declares_its_range() -> None:
    configs = _all_configs()
    expected = {
        "Recipe",
        "SynthCatConfig",
        "AugmentConfig",
        "PointNet2MSGConfig",
        "DifficultyConfig",
    }
    assert expected <= set(configs)
    missing = []
    for name, cls in configs.items():
        hints = typing.get_type_hints(cls)
        for field in dataclasses.fields(cls):
            key = f"{name.rpartition('.')[2]}.{field.name}"
            if "group" in field.metadata or key in _UNRANGED or not _numeric(hints[field.name]):
                continue
            if field_range(field) is None and "check" not in field.metadata:
                missing.append(f"{name}.{field.name}")
    assert not missing, f"numeric fields without a declared range: {missing}"


def test_every_default_lies_in_its_declared_range() -> None:
    for cls in _all_configs().values():
        for field in dataclasses.fields(cls):
            allowed = field_range(field)
            if allowed is None or field.default is dataclasses.MISSING:
                continue
            values = field.default if isinstance(field.default, tuple) else (field.default,)
            flat = [v for v in values for v in (v if isinstance(v, tuple) else (v,))]
            flat = [v for v in flat for v in (v if isinstance(v, tuple) else (v,))]
            for value in flat:
                if isinstance(value, int | float) and not isinstance(value, bool):
                    assert allowed.contains(value), f"{cls.__qualname__}.{field.name}={value}"
    assert not Range(0).contains(math.nan) and Range(0, also=(-1,)).contains(-1)
