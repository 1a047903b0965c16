"""SynthCat: the embedded procedural dataset in the HouseCat6D layout (``docs/synthcat.md``).

Ten HouseCat6D categories built procedurally (:mod:`.shapes`), placed on a textured table and
ray cast into sensor-like RGB-D frames (:mod:`.scenes`), written exactly as HouseCat6D lays out
its files (:mod:`.writer`), so the real HouseCat6D reader reads it. How partial the
observations are (occluders, truncation, transparent depth, noise) is a
:class:`~gce.config.components.difficulty.Difficulty` with named presets. ``gce data synth`` is
:mod:`gce.commands.synthcat`; other code and tests call :func:`generate`.

The names below are imported on first use, so that importing the package costs nothing until a
name is used; the difficulty dataclasses live in :mod:`gce.config.components.difficulty`, where
recipe validation reads them without trimesh and OpenCV.
"""

from __future__ import annotations

import importlib
from typing import Any

_HOMES = {
    "PRESETS": "gce.config.components.difficulty",
    "Difficulty": "gce.config.components.difficulty",
    "DifficultyConfig": "gce.config.components.difficulty",
    "resolve_difficulty": "gce.config.components.difficulty",
    "CATEGORIES": "shapes",
    "NUM_GLOBAL_PARTS": "shapes",
    "PART_NAMES": "shapes",
    "SYMMETRIC_CATEGORIES": "shapes",
    "SynthShape": "shapes",
    "build_instance": "shapes",
    "global_part_id": "shapes",
    "MANIFEST": "writer",
    "MODELS_DIR": "writer",
    "GenerationSummary": "writer",
    "SynthConfig": "writer",
    "generate": "writer",
}

__all__ = sorted(_HOMES)


def __getattr__(name: str) -> Any:
    home = _HOMES.get(name)
    if home is None:
        raise AttributeError(f"module 'gce.data.synthcat' has no attribute {name!r}")
    module = home if home.startswith("gce.") else f"gce.data.synthcat.{home}"
    return getattr(importlib.import_module(module), name)
