"""Short, readable names for runs and sweep points, derived from their overrides.

An override that replaces a whole component node (``pose.fusion={name: gce_value,
feature_dim: 128}``) made names such as ``pose.fusion=_name_gce_value_feature_dim_128_`` and
2 KB wandb run names. Here a value is shown by a short *label*:

- a mapping with a ``name`` (a component node, design §"Plugin groups") -> that name;
- a short scalar (a number, a word, a path's last part up to :data:`MAX_LABEL` characters)
  -> itself, with characters unsafe in file names replaced by ``_``;
- anything else -> its first characters and a hash of the whole value.

:func:`compact_name` joins ``key=label`` parts and adds a hash suffix only when the result
would be longer than :data:`MAX_NAME`; callers that know two values collide (the sweep, over one
axis) disambiguate them with :func:`value_hash`.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Sequence

import yaml

MAX_LABEL = 24
"""Longest label shown verbatim."""
MAX_NAME = 100
"""Longest name; longer ones are cut and end in a hash of the full overrides."""
_UNSAFE = re.compile(r"[^A-Za-z0-9._=+-]+")


def value_hash(text: str, length: int = 6) -> str:
    """The first ``length`` hex digits of the SHA-256 of ``text``."""
    return hashlib.sha256(text.encode()).hexdigest()[:length]


def safe(text: str) -> str:
    """``text`` with every run of characters outside ``[A-Za-z0-9._=+-]`` replaced by ``_``."""
    return _UNSAFE.sub("_", text).strip("_") or "_"


def value_label(value: str) -> str:
    """A short, file-name-safe label of one override value (see the module docstring)."""
    try:
        parsed = yaml.safe_load(value)
    except yaml.YAMLError:
        parsed = value
    if isinstance(parsed, dict):
        name = parsed.get("name")
        if isinstance(name, str) and name:
            rest = {k: v for k, v in parsed.items() if k != "name"}
            label = safe(name)
            return label if not rest else f"{label}-{value_hash(value)}"
    text = safe(value)
    if len(text) <= MAX_LABEL:
        return text
    return f"{text[: MAX_LABEL - 7]}-{value_hash(value)}"


def override_label(override: str) -> str:
    """``key=value`` -> ``key=<label>``; ``~key`` -> ``~key``."""
    key, sep, value = override.partition("=")
    if not sep:
        return safe(override)
    return f"{safe(key)}={value_label(value)}"


def compact_name(parts: Sequence[str], full: Sequence[str] | None = None) -> str:
    """Join labelled parts with ``+``; over :data:`MAX_NAME` characters, cut and add a hash.

    Args:
        parts: Already labelled ``key=label`` parts.
        full: The full overrides the hash is taken of (default ``parts``).
    """
    name = "+".join(parts)
    if len(name) <= MAX_NAME:
        return name
    digest = value_hash("\0".join(full if full is not None else parts), 8)
    return f"{name[: MAX_NAME - 9]}-{digest}"


def run_name(recipe_name: str, overrides: Sequence[str]) -> str:
    """A run's readable name: the recipe name and its labelled overrides (``~key`` dropped).

    ``run_name("housecat", ["pose.fusion={name: gce_value}", "seed=1"])`` ->
    ``housecat pose.fusion=gce_value seed=1``.
    """
    labels = [override_label(o) for o in overrides if not o.startswith("~")]
    joined = " ".join([recipe_name, *labels])
    if len(joined) <= MAX_NAME:
        return joined
    return f"{joined[: MAX_NAME - 9]}-{value_hash(chr(0).join(overrides), 8)}"
