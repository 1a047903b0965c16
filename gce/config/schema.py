"""Typed validation of plain config data against dataclasses.

Recipes are YAML; their shape is declared by dataclasses (the recipe skeleton in
:mod:`gce.config.recipe_schema`, each plugin's ``Config``). :func:`validate_dataclass` checks a
plain mapping against a dataclass and returns an instance, reporting *every* problem at once:
an unknown key (with the nearest valid key), a missing required key, or a wrong type, each
with its full dotted key path and, when known, the file the key came from.

Supported field types: ``int``, ``float`` (ints are accepted), ``bool``, ``str``, ``None``,
``Any``, unions (``X | None``), ``Literal[...]``, ``list[T]``, ``tuple[T, ...]``,
``tuple[A, B]``, ``dict[str, T]`` and nested dataclasses. A field whose metadata has
``group`` is a component node (``{name: ..., **params}``) checked in a second phase against
the ``Config`` of the plugin its name selects.

Numeric ranges: a field whose metadata has ``range`` (a :class:`Range`, or a ``(low, high)``
pair of inclusive bounds where ``None`` means unbounded) has every number of its value checked
(a scalar, or each item of a list or tuple, nested ones too); :func:`bounded` declares such a
field. A field whose metadata has ``check`` (a callable returning a problem or ``None``) gets
that check. Both are part of validation, so a plugin's own ``Config`` gets them too::

    epochs: int = bounded(150, NON_NEGATIVE)
    dropout: float = dataclasses.field(default=0.0, metadata={"range": (0, 1)})
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import types
import typing
from collections.abc import Callable, Mapping
from typing import Any, Literal, Union

from gce.errors import RecipeError, UserError

_MISSING = object()


@dataclasses.dataclass
class ValidationContext:
    """What a validation run knows besides the data.

    Attributes:
        origins: Dotted key path -> file (or ``"command line"``) the value came from.
        errors: Collected problems (one line each).
        on_component: Called for component fields ``(group, node, path)``; returns the value to
            store (phase 2) or None to keep the raw node (phase 1).
    """

    origins: Mapping[str, str] = dataclasses.field(default_factory=dict)
    errors: list[str] = dataclasses.field(default_factory=list)
    on_component: Callable[[str, dict[str, Any], str], Any] | None = None

    def origin_of(self, path: str) -> str | None:
        """Return the file a key path (or its closest ancestor) came from."""
        probe = path
        while probe:
            if probe in self.origins:
                return self.origins[probe]
            probe = probe.rpartition(".")[0]
        return None

    def error(self, path: str, message: str) -> None:
        """Record one problem at ``path``."""
        origin = self.origin_of(path)
        where = f"{path} (from {origin})" if origin else path or "<root>"
        self.errors.append(f"{where}: {message}")


@dataclasses.dataclass(frozen=True)
class Range:
    """Allowed values of a numeric field.

    Attributes:
        low: Lower bound (None: unbounded).
        high: Upper bound (None: unbounded).
        low_open: The lower bound itself is excluded (``> low``).
        high_open: The upper bound itself is excluded (``< high``).
        also: Values allowed besides the interval (e.g. ``-1`` for "every device").
        note: Said after the range in messages (e.g. what ``also`` means).
    """

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    also: tuple[float, ...] = ()
    note: str = ""

    def contains(self, value: float) -> bool:
        """Whether ``value`` is allowed (NaN and infinities never are, when bounded)."""
        if value in self.also:
            return True
        if isinstance(value, float) and not math.isfinite(value):
            return False
        if self.low is not None and (value <= self.low if self.low_open else value < self.low):
            return False
        return self.high is None or (value < self.high if self.high_open else value <= self.high)

    def describe(self) -> str:
        """The range in words: ``>= 0``, ``> 0``, ``in [0, 1]``, ``in [0, 1)``."""
        if self.low is not None and self.high is not None:
            left, right = "(" if self.low_open else "[", ")" if self.high_open else "]"
            text = f"in {left}{_number(self.low)}, {_number(self.high)}{right}"
        elif self.low is not None:
            text = f"{'>' if self.low_open else '>='} {_number(self.low)}"
        elif self.high is not None:
            text = f"{'<' if self.high_open else '<='} {_number(self.high)}"
        else:
            text = "a finite number"
        if self.also:
            text += " or " + " or ".join(_number(v) for v in self.also)
        return f"{text} ({self.note})" if self.note else text


def _number(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else str(value)


NON_NEGATIVE = Range(0)
"""``>= 0``: epochs, worker counts, weights of loss terms, seeds."""
POSITIVE = Range(0, low_open=True)
"""``> 0``: learning rates, temperatures, radii, thresholds."""
AT_LEAST_ONE = Range(1)
"""``>= 1``: batch sizes, point counts, widths, heads, intervals."""
PROBABILITY = Range(0, 1)
"""``in [0, 1]``: probabilities and fractions."""
DROPOUT = Range(0, 1, high_open=True)
"""``in [0, 1)``: dropout rates (1 would zero every activation)."""


def bounded(default: Any, allowed: Range | tuple[float | None, float | None], doc: str = "") -> Any:
    """Declare a dataclass field whose numbers must lie in ``allowed``.

    Args:
        default: The default value (a list is copied per instance).
        allowed: A :class:`Range`, or ``(low, high)`` inclusive bounds (``None``: unbounded).
        doc: Optional description kept in the field metadata.
    """
    metadata = {"range": allowed, "doc": doc}
    if isinstance(default, list | dict):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


HASH_OMITS_DEFAULT = "hash_omits_default"
"""Field metadata key: the artifact hash leaves the field out while it holds its default."""


def added_option(default: Any) -> Any:
    """Declare an option added after artifacts were hashed without it.

    At its default the option reproduces the earlier behaviour, so the artifact hash leaves it
    out (:func:`gce.pipeline.store.canonical_json`): artifacts trained before the option
    existed keep their hash and are reused. Any other value enters the hash as usual.
    """
    return dataclasses.field(default=default, metadata={HASH_OMITS_DEFAULT: True})


def field_range(field: dataclasses.Field[Any]) -> Range | None:
    """Return a field's declared :class:`Range` (metadata ``range``), or None."""
    allowed = field.metadata.get("range")
    if allowed is None or isinstance(allowed, Range):
        return allowed
    low, high = allowed
    return Range(low, high)


def _numbers(value: Any) -> list[tuple[str, float]]:
    """``(key suffix, number)`` for every number in a scalar or a (nested) sequence or mapping."""
    if isinstance(value, bool):
        return []
    if isinstance(value, int | float):
        return [("", value)]
    if isinstance(value, list | tuple):
        return [
            (f"[{index}]{suffix}", number)
            for index, item in enumerate(value)
            for suffix, number in _numbers(item)
        ]
    if isinstance(value, Mapping):
        return [
            (f".{key}{suffix}", number)
            for key, item in value.items()
            for suffix, number in _numbers(item)
        ]
    return []


def range_problems(field: dataclasses.Field[Any], value: Any) -> list[tuple[str, str]]:
    """Return ``(index suffix, problem)`` for every value of ``field`` its metadata rejects."""
    problems = []
    allowed = field_range(field)
    if allowed is not None:
        for suffix, number in _numbers(value):
            if not allowed.contains(number):
                problem = f"{number!r} is out of range: must be {allowed.describe()}."
                problems.append((suffix, problem))
    check = field.metadata.get("check")
    if check is not None and not problems:
        problem = check(value)
        if problem:
            problems.append(("", problem))
    return problems


def check_ranges(instance: Any) -> None:
    """Raise ``ValueError`` naming the first field of a dataclass instance out of its range.

    For ``__post_init__`` of configs that are also built directly, not only from recipes.
    """
    for field in dataclasses.fields(instance):
        for suffix, problem in range_problems(field, getattr(instance, field.name)):
            raise ValueError(f"{field.name}{suffix}: {problem}")


def component_field(group: str, default: Any = _MISSING, doc: str = "") -> Any:
    """Declare a dataclass field holding a component node of plugin ``group``."""
    metadata = {"group": group, "doc": doc}
    if default is _MISSING:
        return dataclasses.field(metadata=metadata)
    if isinstance(default, dict):
        return dataclasses.field(default_factory=lambda: dict(default), metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def _type_name(tp: Any) -> str:
    if tp is type(None):
        return "null"
    if isinstance(tp, type):
        return {"str": "string", "int": "integer", "float": "number", "bool": "boolean"}.get(
            tp.__name__, tp.__name__
        )
    return str(tp).replace("typing.", "")


def _describe(value: Any) -> str:
    text = repr(value)
    text = text if len(text) <= 60 else text[:57] + "..."
    return f"{text} ({type(value).__name__})"


def _kind(tp: Any) -> str:
    origin = typing.get_origin(tp) or tp
    if (dataclasses.is_dataclass(tp) and isinstance(tp, type)) or origin is dict:
        return "mapping"
    if origin in (list, tuple):
        return "sequence"
    return "scalar"


def _kind_of(value: Any) -> str:
    if isinstance(value, Mapping):
        return "mapping"
    if isinstance(value, list | tuple):
        return "sequence"
    return "scalar"


def _check(tp: Any, value: Any, path: str, ctx: ValidationContext) -> Any:
    """Return ``value`` converted to ``tp`` or record an error and return ``_MISSING``."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any or tp is object:
        return value
    if origin is Union or origin is types.UnionType:
        if value is None and type(None) in args:
            return None
        same_kind = [a for a in args if _kind(a) == _kind_of(value)]
        if len(same_kind) == 1:  # report the nested errors of the one plausible option
            return _check(same_kind[0], value, path, ctx)
        for option in args:
            probe = ValidationContext(ctx.origins, [], ctx.on_component)
            converted = _check(option, value, path, probe)
            if not probe.errors:
                return converted
        expected = " or ".join(_type_name(a) for a in args)
        ctx.error(path, f"expected {expected}, got {_describe(value)}")
        return _MISSING
    if origin is Literal:
        if value in args and not (isinstance(value, bool) and True in args and value is not True):
            return value
        choices = ", ".join(repr(a) for a in args)
        suggestion = difflib.get_close_matches(str(value), [str(a) for a in args], n=1)
        hint = f" Did you mean {suggestion[0]!r}?" if suggestion else ""
        ctx.error(path, f"{value!r} is not one of {choices}.{hint}")
        return _MISSING
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if not isinstance(value, Mapping):
            ctx.error(path, f"expected a mapping of {tp.__name__} keys, got {_describe(value)}")
            return _MISSING
        return _check_dataclass(tp, value, path, ctx)
    if origin in (list, tuple) or tp in (list, tuple):
        if not isinstance(value, list | tuple):
            ctx.error(path, f"expected a list, got {_describe(value)}")
            return _MISSING
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                ctx.error(path, f"expected a list of {len(args)} items, got {len(value)}")
                return _MISSING
            items = [
                _check(a, v, f"{path}[{i}]", ctx)
                for i, (a, v) in enumerate(zip(args, value, strict=True))
            ]
        else:
            item_type = args[0] if args else Any
            items = [_check(item_type, v, f"{path}[{i}]", ctx) for i, v in enumerate(value)]
        return tuple(items) if (origin or tp) is tuple else items
    if origin is dict or tp is dict:
        if not isinstance(value, Mapping):
            ctx.error(path, f"expected a mapping, got {_describe(value)}")
            return _MISSING
        value_type = args[1] if len(args) == 2 else Any
        return {k: _check(value_type, v, f"{path}.{k}", ctx) for k, v in value.items()}
    if tp is type(None):
        if value is None:
            return None
    elif tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif tp is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
    elif tp is str:
        if isinstance(value, str):
            return value
    elif isinstance(tp, type):
        if isinstance(value, tp):
            return value
    else:
        raise TypeError(f"unsupported schema type {tp!r} at {path}")
    ctx.error(path, f"expected {_type_name(tp)}, got {_describe(value)}")
    return _MISSING


def _check_dataclass(cls: type, data: Mapping[str, Any], path: str, ctx: ValidationContext) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    prefix = f"{path}." if path else ""
    for key in data:
        if key not in fields:
            suggestion = difflib.get_close_matches(str(key), list(fields), n=1, cutoff=0.5)
            hint = f" Did you mean '{suggestion[0]}'?" if suggestion else ""
            valid = ", ".join(fields) or "(none)"
            ctx.error(f"{prefix}{key}", f"unknown key.{hint} Valid keys here: {valid}.")
    values: dict[str, Any] = {}
    for name, field in fields.items():
        key_path = f"{prefix}{name}"
        group = field.metadata.get("group")
        if name not in data:
            if field.default is not dataclasses.MISSING:
                default = field.default
            elif field.default_factory is not dataclasses.MISSING:
                default = field.default_factory()
            else:
                ctx.error(key_path, f"missing required key (expected {_type_name(hints[name])}).")
                continue
            if group is not None and default is not None:  # defaults are validated nodes too
                converted = _check_component(group, default, key_path, ctx)
                if converted is not _MISSING:
                    values[name] = converted
            continue
        if group is not None:
            converted = _check_component(group, data[name], key_path, ctx)
        else:
            converted = _check(hints[name], data[name], key_path, ctx)
            if converted is not _MISSING:
                for suffix, problem in range_problems(field, converted):
                    ctx.error(f"{key_path}{suffix}", problem)
        if converted is not _MISSING:
            values[name] = converted
    if ctx.errors:
        return _MISSING
    try:
        return cls(**values)
    except (TypeError, ValueError, ArithmeticError) as error:  # a __post_init__ check
        ctx.error(path, str(error))
        return _MISSING


def _check_component(group: str, node: Any, path: str, ctx: ValidationContext) -> Any:
    if node is None:
        return None
    if not isinstance(node, Mapping) or not isinstance(node.get("name"), str):
        ctx.error(
            path,
            f"expected a component node {{name: <a {group} name>, ...parameters}}, "
            f"got {_describe(node)}",
        )
        return _MISSING
    if ctx.on_component is None:
        return dict(node)
    try:
        return ctx.on_component(group, dict(node), path)
    except RecipeError as error:
        lines = [line.removeprefix("  - ") for line in str(error).splitlines()[1:]]
        ctx.errors.extend(lines or [str(error)])
    except UserError as error:
        ctx.error(path, str(error))
    return _MISSING


def validate_dataclass(
    cls: type,
    data: Mapping[str, Any],
    path: str = "",
    context: ValidationContext | None = None,
    source: str | None = None,
) -> Any:
    """Validate ``data`` against dataclass ``cls`` and return an instance.

    Args:
        cls: The dataclass describing valid data.
        data: A plain mapping (e.g. ``OmegaConf.to_container(..., resolve=True)``).
        path: Dotted key path of ``data`` within its document, for messages.
        context: Origins and the component hook; a fresh one when omitted.
        source: Shown in the error heading (e.g. the recipe file).

    Returns:
        An instance of ``cls``.

    Raises:
        RecipeError: Listing every problem found, one per line.
    """
    ctx = context or ValidationContext()
    result = _check_dataclass(cls, data, path, ctx) if isinstance(data, Mapping) else _MISSING
    if not isinstance(data, Mapping):
        ctx.error(path, f"expected a mapping, got {_describe(data)}")
    if ctx.errors or result is _MISSING:
        heading = f"invalid config{f' in {source}' if source else ''}"
        count = len(ctx.errors)
        lines = "\n".join(f"  - {line}" for line in ctx.errors)
        raise RecipeError(f"{heading} ({count} problem{'s' if count != 1 else ''}):\n{lines}")
    return result
