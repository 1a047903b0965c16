"""Dataclass validation: types, unknown keys with suggestions, missing keys, every error."""

from __future__ import annotations

import dataclasses
from typing import Literal

import pytest

from gce.config.schema import ValidationContext, validate_dataclass
from gce.errors import RecipeError


@dataclasses.dataclass
class Inner:
    width: int = 4
    ratio: float = 0.5


@dataclasses.dataclass
class Outer:
    name: str
    mode: Literal["fast", "exact"] = "fast"
    inner: Inner = dataclasses.field(default_factory=Inner)
    sizes: tuple[int, ...] = (1, 2)
    pair: tuple[int, str] = (1, "a")
    tags: list[str] = dataclasses.field(default_factory=list)
    extra: dict[str, float] = dataclasses.field(default_factory=dict)
    maybe: int | None = None
    flag: bool = False


def test_valid_data_is_converted() -> None:
    result = validate_dataclass(
        Outer,
        {
            "name": "x",
            "inner": {"ratio": 1},
            "sizes": [3, 4],
            "pair": [2, "b"],
            "extra": {"a": 2},
            "maybe": 3,
        },
    )
    assert result.inner == Inner(4, 1.0) and isinstance(result.inner.ratio, float)
    assert result.sizes == (3, 4) and result.pair == (2, "b") and result.extra == {"a": 2.0}


def test_every_problem_is_reported_with_its_path_and_origin() -> None:
    ctx = ValidationContext(origins={"inner": "base.yaml", "inner.widht": "child.yaml"})
    with pytest.raises(RecipeError) as excinfo:
        validate_dataclass(
            Outer,
            {"inner": {"widht": 3, "ratio": "big"}, "mode": "fsat", "flag": 1, "sizes": [1, "2"]},
            context=ctx,
            source="r.yaml",
        )
    message = str(excinfo.value)
    assert "invalid config in r.yaml (6 problems)" in message
    assert "inner.widht (from child.yaml): unknown key. Did you mean 'width'?" in message
    assert "inner.ratio (from base.yaml): expected number, got 'big'" in message
    assert "mode: 'fsat' is not one of 'fast', 'exact'. Did you mean 'fast'?" in message
    assert "flag: expected boolean, got 1 (int)" in message
    assert "sizes[1]: expected integer" in message
    assert "name: missing required key" in message


def test_bool_is_not_an_int_and_int_is_a_float() -> None:
    with pytest.raises(RecipeError, match=r"inner\.width: expected integer, got True"):
        validate_dataclass(Outer, {"name": "x", "inner": {"width": True}})
    assert validate_dataclass(Inner, {"ratio": 2}).ratio == 2.0


def test_tuple_length_is_checked() -> None:
    with pytest.raises(RecipeError, match="pair: expected a list of 2 items"):
        validate_dataclass(Outer, {"name": "x", "pair": [1]})
