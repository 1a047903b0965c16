"""The category tables of the supported datasets: names in id order and symmetric classes.

One source for the readers (:mod:`gce.data`), SynthCat (:mod:`gce.data.synthcat`) and the
evaluation protocols (:mod:`gce.metrics.protocols`); docs/reference-behaviour.md#housecat6d-layout
and
#nocs-layout.
"""

from __future__ import annotations

HOUSECAT6D_CATEGORIES: tuple[str, ...] = (
    "box",
    "bottle",
    "can",
    "cup",
    "remote",
    "teapot",
    "cutlery",
    "glass",
    "shoe",
    "tube",
)
"""HouseCat6D classes in the dataset's order; the file's class id is index + 1."""

HOUSECAT6D_SYMMETRIC: frozenset[str] = frozenset({"bottle", "can", "glass"})
"""HouseCat6D classes symmetric about the object's y axis."""

NOCS_CATEGORIES: tuple[str, ...] = ("bottle", "bowl", "camera", "can", "laptop", "mug")
"""NOCS (CAMERA25 / REAL275) classes in the dataset's order; class id = index + 1."""

NOCS_SYMMETRIC: frozenset[str] = frozenset({"bottle", "bowl", "can"})
"""NOCS classes symmetric about y (the mug is symmetric only when its handle is hidden)."""


def symmetric_ids(categories: tuple[str, ...], symmetric: frozenset[str]) -> frozenset[int]:
    """The 0-based ids of the symmetric classes."""
    return frozenset(i for i, name in enumerate(categories) if name in symmetric)
