"""Checks of the per-object arrays of a label pickle, shared by the HouseCat6D and NOCS readers.

A label pickle (HouseCat6D ``labels/*_label.pkl``, NOCS ``*_label.pkl`` after the SPD/DPDN
preprocessing; docs/datasets.md) is a dict of arrays whose first axis is the objects. The files
are untrusted input: a scalar where an array belongs, NaN ids, text or ragged entries are
refused here with the file, the key and the object, never passed on as a numpy traceback.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from gce.errors import DataError

__all__ = ["integer_ids", "label_entry", "object_count"]

_FIX = "Fix the label file, or run `gce data check` on the root to list every bad label."


def object_count(labels: dict, keys: Sequence[str], path: Path) -> int:
    """The number of objects: the common length of the label arrays ``keys``.

    Raises:
        DataError: A key holds a single value, or the arrays differ in length.
    """
    for key in keys:
        if np.ndim(labels[key]) == 0 and not isinstance(labels[key], list | tuple):
            raise DataError(
                f"{path}: '{key}' is a single value ({labels[key]!r}), not one entry per object: "
                "every label key holds an array whose first axis is the objects "
                f"(docs/datasets.md). {_FIX}"
            )
    lengths = {key: len(labels[key]) for key in keys}
    if len(set(lengths.values())) > 1:
        raise DataError(
            f"{path}: label arrays differ in length: {lengths}; every key holds one entry "
            "per object. Re-generate the label file, or run `gce data check` on the root."
        )
    return next(iter(lengths.values()), 0)


def label_entry(labels: dict, key: str, i: int, shape: tuple[int, ...], path: Path) -> np.ndarray:
    """Object ``i`` of label array ``key`` as float32 of ``shape``.

    Raises:
        DataError: The entry does not hold ``prod(shape)`` finite numbers.
    """
    try:
        value = np.asarray(labels[key][i], dtype=np.float32).reshape(shape)
    except (TypeError, ValueError):
        found = np.shape(labels[key][i])
        raise DataError(
            f"{path}: '{key}' of object {i} has shape {found}, expected {shape} (see "
            "docs/datasets.md). Fix the label file, or run `gce data check` on the root."
        ) from None
    if not np.isfinite(value).all():
        raise DataError(f"{path}: '{key}' of object {i} holds NaN or infinite values. {_FIX}")
    return value


def integer_ids(labels: dict, key: str, path: Path) -> np.ndarray:
    """Label array ``key`` as int64, refusing NaN, fractions, text and nested arrays.

    Raises:
        DataError: Naming the file, the key and the first bad object.
    """
    try:
        values = np.asarray(labels[key])
    except ValueError:  # ragged nested lists
        values = np.asarray(labels[key], dtype=object)
    fix = "Fix the label file, or run `gce data check` on the root to list every bad label."
    if values.ndim != 1:
        raise DataError(
            f"{path}: '{key}' has shape {values.shape}, expected one integer per object (a 1-D "
            f"array). {fix}"
        )
    if values.dtype.kind in "iub":
        return values.astype(np.int64)
    for index, value in enumerate(values):
        number = value.item() if isinstance(value, np.generic) else value
        ok = isinstance(number, int | float) and not isinstance(number, bool)
        if not ok or not np.isfinite(number) or float(number) != int(number):
            raise DataError(
                f"{path}: '{key}' of object {index} is {number!r}, not an integer id. {fix}"
            )
    return values.astype(np.float64).astype(np.int64)
