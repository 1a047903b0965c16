"""What code computes a stage: gce's per-stage code version and the plugins a stage uses.

A stage's artifact hash (:func:`gce.pipeline.store.artifact_hash`) covers the code that computes
it, so that an artifact in the store is never reused by code that would compute something else:

- gce's own code enters as the stage's :attr:`gce.pipeline.runner.Stage.code_version`, an
  integer bumped whenever gce changes what that stage computes (its losses, its sampling, its
  on-disk format). gce's built-in components (``distribution: gce``) are covered by it: a gce
  release that leaves a stage's semantics alone reuses its artifacts.
- A third-party plugin enters as its distribution name and version, and, when it is installed
  in editable mode (``pip install -e``: ``direct_url.json`` says ``dir_info.editable``), the
  sha256 of its source files as well, because an editable plugin's code changes without its
  version. Bumping a plugin's version retrains the stages that use it and reuses all others.

:func:`plugin_records` returns the same facts for ``artifact.json``.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import json
from collections.abc import Iterable, Mapping
from importlib import metadata
from pathlib import Path
from typing import Any

from gce.registry import BUILTIN_DISTRIBUTION, Registry

__all__ = ["component_keys", "editable_source_hash", "plugin_code", "plugin_records"]

SOURCE_SUFFIXES = (".py", ".pyi", ".c", ".cc", ".cpp", ".cu", ".h", ".hpp", ".cuh")
"""Files whose content is an editable plugin's code (compiled extensions included)."""


def component_keys(value: Any) -> list[tuple[str, str]]:
    """The ``(group, name)`` of every recipe component inside a stage config, in order.

    A component is a :class:`gce.config.recipe.ComponentSpec` (anything with ``group``,
    ``name`` and ``node()``), found inside dataclasses, mappings and sequences.
    """
    import dataclasses

    found: list[tuple[str, str]] = []

    def walk(node: Any) -> None:
        if hasattr(node, "group") and hasattr(node, "name") and callable(getattr(node, "node", 0)):
            key = (str(node.group), str(node.name))
            if key not in found:
                found.append(key)
            walk(node.config)
        elif dataclasses.is_dataclass(node) and not isinstance(node, type):
            for field in dataclasses.fields(node):
                walk(getattr(node, field.name))
        elif isinstance(node, Mapping):
            for child in node.values():
                walk(child)
        elif isinstance(node, list | tuple):
            for child in node:
                walk(child)

    walk(value)
    return found


def _is_editable(distribution: str) -> bool:
    try:
        text = metadata.distribution(distribution).read_text("direct_url.json")
    except metadata.PackageNotFoundError:
        return False
    if not text:
        return False
    try:
        return bool(json.loads(text).get("dir_info", {}).get("editable", False))
    except (ValueError, AttributeError):
        return False


@functools.lru_cache(maxsize=64)
def editable_source_hash(target: str) -> str | None:
    """sha256 of the source files of the top-level package an entry point ``target`` lives in.

    Args:
        target: ``module:attribute`` of the entry point.

    Returns:
        The hex digest over every source file's relative path and bytes (sorted), or None
        when the module cannot be located without importing it.
    """
    top = target.partition(":")[0].split(".")[0]
    try:
        spec = importlib.util.find_spec(top)
    except (ImportError, ValueError):
        return None
    if spec is None:
        return None
    if spec.submodule_search_locations:
        roots = [Path(p) for p in spec.submodule_search_locations]
        files = sorted(
            (f.relative_to(root).as_posix(), f)
            for root in roots
            for f in root.rglob("*")
            if f.is_file() and f.suffix in SOURCE_SUFFIXES and "__pycache__" not in f.parts
        )
    elif spec.origin and Path(spec.origin).is_file():
        files = [(Path(spec.origin).name, Path(spec.origin))]
    else:
        return None
    digest = hashlib.sha256()
    for relative, path in files:
        digest.update(relative.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


def _record(registry: Registry, group: str, name: str) -> dict[str, Any]:
    info = registry.info(group, name)
    record: dict[str, Any] = {
        "component": f"{group}/{name}",
        "distribution": info.distribution,
        "version": info.version,
    }
    if info.distribution != BUILTIN_DISTRIBUTION and _is_editable(info.distribution):
        record["editable_source_sha256"] = editable_source_hash(info.target)
    return record


def plugin_records(registry: Registry, components: Iterable[tuple[str, str]]) -> list[dict]:
    """Provenance of each component, for ``artifact.json``.

    Returns:
        One ``{"component", "distribution", "version"}`` per component (plus
        ``editable_source_sha256`` for an editable third-party install).
    """
    return [_record(registry, group, name) for group, name in components]


def plugin_code(registry: Registry, components: Iterable[tuple[str, str]]) -> dict[str, str]:
    """The hashed part of :func:`plugin_records`: third-party components only.

    Returns:
        ``{"group/name": "distribution version[ src:<sha256>]"}``; gce's built-ins are left
        out (the stage's code version covers them).
    """
    code = {}
    for record in plugin_records(registry, components):
        if record["distribution"] == BUILTIN_DISTRIBUTION:
            continue
        value = f"{record['distribution']} {record['version']}"
        if record.get("editable_source_sha256"):
            value += f" src:{record['editable_source_sha256']}"
        code[record["component"]] = value
    return code
