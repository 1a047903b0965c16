"""SynthCat: the embedded procedural dataset, written in the HouseCat6D layout (docs/datasets.md).

Ten HouseCat6D categories built procedurally (:mod:`.shapes`), placed on a textured table and
ray cast into sensor-like RGB-D frames (:mod:`.scenes`), written exactly as HouseCat6D lays out
its files (:mod:`.writer`), so the real HouseCat6D reader reads it. ``gce data synth`` is
:mod:`.command`; other code and tests call :func:`generate`.
"""

from gce.data.synthcat.shapes import (
    CATEGORIES,
    NUM_GLOBAL_PARTS,
    PART_NAMES,
    SYMMETRIC_CATEGORIES,
    SynthShape,
    build_instance,
    global_part_id,
)
from gce.data.synthcat.writer import (
    MANIFEST,
    MODELS_DIR,
    GenerationSummary,
    SynthConfig,
    generate,
)

__all__ = [
    "CATEGORIES",
    "MANIFEST",
    "MODELS_DIR",
    "NUM_GLOBAL_PARTS",
    "PART_NAMES",
    "SYMMETRIC_CATEGORIES",
    "GenerationSummary",
    "SynthConfig",
    "SynthShape",
    "build_instance",
    "generate",
    "global_part_id",
]
