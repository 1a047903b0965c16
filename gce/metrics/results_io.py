"""Reading, validating and writing standard per-image result pickles.

The format is the one NOCS / SPD / DPDN / VI-Net / AG-Pose / SecondPose write: one pickle per
image holding a dict of numpy arrays (docs/reference-behaviour.md#result-files). Result pickles are
untrusted input, so they are read with :mod:`gce.safe_pickle` (numpy arrays and builtin
containers only). Malformed input (a missing key, mismatched lengths, wrong shapes, a last RT
row that is not ``[0, 0, 0, 1]``, an empty folder) raises :class:`~gce.errors.UserError` naming
the file and key; NaN / inf values only warn, and evaluation then behaves as the reference does.
"""

from __future__ import annotations

import dataclasses
import pickle
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gce import safe_pickle
from gce.errors import UserError

REQUIRED_KEYS: tuple[str, ...] = (
    "gt_class_ids",
    "gt_RTs",
    "gt_scales",
    "pred_class_ids",
    "pred_RTs",
    "pred_scales",
    "pred_scores",
)
"""Keys every result dict must hold."""

_SHAPES: dict[str, tuple[str, tuple[int, ...]]] = {
    "gt_class_ids": ("G", ()),
    "gt_RTs": ("G", (4, 4)),
    "gt_scales": ("G", (3,)),
    "gt_handle_visibility": ("G", ()),
    "gt_visib_fract": ("G", ()),
    "pred_class_ids": ("P", ()),
    "pred_RTs": ("P", (4, 4)),
    "pred_scales": ("P", (3,)),
    "pred_scores": ("P", ()),
    "pred_bboxes": ("P", (4,)),
}

_FIX = (
    "Each result pickle must hold one dict in the standard NOCS/AG-Pose format: gt_class_ids "
    "(G,), gt_RTs (G,4,4), gt_scales (G,3), optional gt_handle_visibility (G,) and "
    "gt_visib_fract (G,) (visible fraction in [0, 1]), pred_class_ids "
    "(P,), pred_RTs (P,4,4), pred_scales (P,3), pred_scores (P,), optional pred_bboxes (P,4)."
)


class EvaluationWarning(UserWarning):
    """Suspicious but accepted evaluation input (NaN / inf values, zero boxes, score ties)."""


@dataclasses.dataclass
class ImageResult:
    """One image's validated result arrays (dtypes as stored in the file).

    Attributes:
        source: Where the result came from (file path or image key), for messages.
        gt_class_ids: (G,) int class ids (0 = background, ignored).
        gt_RTs: (G, 4, 4) ``[s·R | t]`` GT transforms.
        gt_scales: (G, 3) GT box extents in the frame where ``s·R`` applies.
        gt_handle_visibility: (G,) int handle visibility (ones when the file has none).
        pred_class_ids: (P,) int predicted class ids.
        pred_RTs: (P, 4, 4) predicted transforms.
        pred_scales: (P, 3) predicted box extents.
        pred_scores: (P,) ranking scores.
        gt_visib_fract: (G,) float64 visible fraction of each GT in [0, 1], or None when the
            file has none (older files, other methods' files, datasets without it).
    """

    source: str
    gt_class_ids: np.ndarray
    gt_RTs: np.ndarray  # noqa: N815 - the standard result key
    gt_scales: np.ndarray
    gt_handle_visibility: np.ndarray
    pred_class_ids: np.ndarray
    pred_RTs: np.ndarray  # noqa: N815 - the standard result key
    pred_scales: np.ndarray
    pred_scores: np.ndarray
    gt_visib_fract: np.ndarray | None = None


def _as_array(value: Any, source: str, key: str) -> np.ndarray:
    if hasattr(value, "detach"):  # a torch tensor handed to write_result / PoseMAP
        value = value.detach().cpu().numpy()
    try:
        array = np.asarray(value)
    except Exception as error:  # ragged lists and the like
        raise UserError(f"{source}: key '{key}' is not an array ({error}). {_FIX}") from error
    if array.dtype == object or not (np.issubdtype(array.dtype, np.number) or array.dtype == bool):
        raise UserError(
            f"{source}: key '{key}' holds {array.dtype} values, expected numbers. {_FIX}"
        )
    return array


def _check_shape(array: np.ndarray, count: int, tail: tuple[int, ...], source: str, key: str):
    if count == 0 and array.size == 0:
        return np.zeros((0, *tail), dtype=array.dtype)
    if array.shape != (count, *tail):
        expected = "(" + ", ".join(str(d) for d in (count, *tail)) + ("," if not tail else "")
        raise UserError(
            f"{source}: key '{key}' has shape {array.shape}, expected {expected}) to match the "
            f"{'GT' if key.startswith('gt') else 'prediction'} count {count}. {_FIX}"
        )
    return array


def _class_ids(array: np.ndarray, source: str, key: str, num_classes: int | None) -> np.ndarray:
    if array.ndim != 1:
        raise UserError(f"{source}: key '{key}' has shape {array.shape}, expected (N,). {_FIX}")
    if array.size and not np.all(np.isfinite(array) & (array == np.round(array))):
        raise UserError(f"{source}: key '{key}' holds non-integer class ids. {_FIX}")
    ids = array.astype(np.int64)
    if num_classes is not None and ids.size and (ids.min() < 0 or ids.max() > num_classes):
        bad = ids[(ids < 0) | (ids > num_classes)][0]
        raise UserError(
            f"{source}: key '{key}' holds class id {bad}, outside 0..{num_classes} of this "
            "protocol. Check --protocol (nocs has 6 classes, housecat6d 10) and that ids are "
            "1-based with 0 for background."
        )
    return ids


def _check_last_row(RTs: np.ndarray, source: str, key: str) -> None:
    if RTs.shape[0] == 0:
        return
    bad = ~np.all(RTs[:, 3, :] == np.array([0, 0, 0, 1]), axis=1)
    if bad.any():
        index = int(np.flatnonzero(bad)[0])
        raise UserError(
            f"{source}: key '{key}'[{index}] has last row {RTs[index, 3, :].tolist()}, expected "
            "exactly [0, 0, 0, 1] (the reference evaluator exits on this). Write the 4x4 "
            "[s*R | t] matrix with a homogeneous last row."
        )


SINGULAR_DET = 1e-12
"""``|det(sR)|`` at or below this (an object of 0.1 mm scale) leaves the rotation undefined."""


def _warn_singular(RTs: np.ndarray, source: str, key: str) -> None:
    if RTs.shape[0] == 0 or not np.issubdtype(RTs.dtype, np.floating):
        return
    with np.errstate(invalid="ignore", over="ignore"):
        det = np.linalg.det(RTs[:, :3, :3].astype(np.float64))
    bad = np.flatnonzero(
        np.isfinite(RTs[:, :3, :3]).all(axis=(1, 2)) & ~(np.abs(det) > SINGULAR_DET)
    )
    if bad.size == 0:
        return
    what = (
        "GT instance(s) whose rotation is undefined: they can never be matched and count as "
        "misses. Fix these GT poses"
        if key == "gt_RTs"
        else "prediction(s) whose rotation is undefined: their pose errors are NaN and never a hit"
    )
    warnings.warn(
        f"{source}: key '{key}' has a singular rotation-scale block sR (|det| <= "
        f"{SINGULAR_DET:g}) at index {bad.tolist()}: {bad.size} {what}.",
        EvaluationWarning,
        stacklevel=4,
    )


def _warn_not_finite(array: np.ndarray, source: str, key: str) -> None:
    if np.issubdtype(array.dtype, np.floating) and not np.all(np.isfinite(array)):
        count = int(np.count_nonzero(~np.isfinite(array)))
        warnings.warn(
            f"{source}: key '{key}' holds {count} NaN/inf value(s); a NaN IoU or pose error is "
            "never a hit (the reference evaluator counts a NaN pose error as one; gce does not).",
            EvaluationWarning,
            stacklevel=4,
        )


def validate_result(
    data: Any, source: str = "<result>", num_classes: int | None = None
) -> ImageResult:
    """Check one result dict and return its arrays.

    Args:
        data: The unpickled object (must be a dict in the standard format).
        source: File path or image key used in messages.
        num_classes: Number of non-background classes of the protocol; class ids above it are
            an error. None skips that check.

    Returns:
        The validated :class:`ImageResult` (array dtypes preserved).

    Raises:
        UserError: A key is missing, an array has the wrong shape or length, a class id is out
            of range, or an RT's last row is not ``[0, 0, 0, 1]``.
    """
    if not isinstance(data, Mapping):
        raise UserError(
            f"{source}: holds a {type(data).__name__}, expected one dict per image. {_FIX}"
        )
    missing = [key for key in REQUIRED_KEYS if key not in data]
    if missing:
        raise UserError(f"{source}: missing key(s) {', '.join(map(repr, missing))}. {_FIX}")
    arrays = {key: _as_array(data[key], source, key) for key in REQUIRED_KEYS}
    for key in ("gt_handle_visibility", "gt_visib_fract", "pred_bboxes"):
        if data.get(key) is not None:
            arrays[key] = _as_array(data[key], source, key)
    counts = {
        "G": len(_class_ids(arrays["gt_class_ids"], source, "gt_class_ids", num_classes)),
        "P": len(_class_ids(arrays["pred_class_ids"], source, "pred_class_ids", num_classes)),
    }
    for key, array in list(arrays.items()):
        letter, tail = _SHAPES[key]
        arrays[key] = _check_shape(array, counts[letter], tail, source, key)
    if "gt_handle_visibility" not in arrays:
        arrays["gt_handle_visibility"] = np.ones(counts["G"], dtype=np.int64)
    _check_last_row(arrays["gt_RTs"], source, "gt_RTs")
    _check_last_row(arrays["pred_RTs"], source, "pred_RTs")
    for key in ("gt_RTs", "gt_scales", "pred_RTs", "pred_scales", "pred_scores"):
        _warn_not_finite(arrays[key], source, key)
    _warn_singular(arrays["gt_RTs"], source, "gt_RTs")
    _warn_singular(arrays["pred_RTs"], source, "pred_RTs")
    visib = arrays.get("gt_visib_fract")
    if visib is not None:
        visib = visib.astype(np.float64)
        if not np.all((visib >= 0) & (visib <= 1)):
            raise UserError(
                f"{source}: key 'gt_visib_fract' must hold visible fractions in [0, 1], got "
                f"{visib.tolist()}. Drop the key if the visibility is unknown."
            )
    boxes = arrays.get("pred_bboxes")
    if boxes is not None and boxes.size and np.any(np.all(boxes == 0, axis=1)):
        warnings.warn(
            f"{source}: key 'pred_bboxes' has an all-zero row; the reference evaluator's "
            "trim_zeros assertion rejects this. gce does not use 2D boxes and goes on.",
            EvaluationWarning,
            stacklevel=3,
        )
    return ImageResult(
        source=source,
        gt_class_ids=_class_ids(arrays["gt_class_ids"], source, "gt_class_ids", None),
        gt_RTs=arrays["gt_RTs"],
        gt_scales=arrays["gt_scales"],
        gt_handle_visibility=arrays["gt_handle_visibility"],
        pred_class_ids=_class_ids(arrays["pred_class_ids"], source, "pred_class_ids", None),
        pred_RTs=arrays["pred_RTs"],
        pred_scales=arrays["pred_scales"],
        pred_scores=arrays["pred_scores"],
        gt_visib_fract=visib,
    )


def find_result_files(path: str | Path) -> list[Path]:
    """List the result pickles under ``path`` (searched recursively, sorted by path).

    Args:
        path: A folder (searched recursively for ``*.pkl``) or one ``.pkl`` file.

    Returns:
        The files, sorted by their path string.

    Raises:
        UserError: The path does not exist or the folder holds no ``.pkl`` file.
    """
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise UserError(f"{path}: no such file or folder. Pass a results folder or one .pkl.")
    files = sorted((p for p in path.rglob("*.pkl") if p.is_file()), key=lambda p: str(p))
    if not files:
        raise UserError(
            f"{path}: no result pickles (*.pkl) found in this folder or below. Point gce "
            "evaluate at the folder your test run wrote its per-image results to."
        )
    return files


def load_result(path: str | Path, num_classes: int | None = None) -> ImageResult:
    """Read and validate one result pickle with the restricted unpickler.

    Args:
        path: The pickle.
        num_classes: See :func:`validate_result`.

    Returns:
        The validated result.
    """
    return validate_result(safe_pickle.load(path), str(path), num_classes)


def load_results(path: str | Path, num_classes: int | None = None) -> list[ImageResult]:
    """Read every result pickle under ``path`` (see :func:`find_result_files`).

    Args:
        path: Folder or file.
        num_classes: See :func:`validate_result`.

    Returns:
        One :class:`ImageResult` per file, in sorted path order.
    """
    return [load_result(file, num_classes) for file in find_result_files(path)]


def result_to_dict(result: ImageResult) -> dict[str, np.ndarray]:
    """The standard result dict of an :class:`ImageResult`.

    Args:
        result: Validated result.

    Returns:
        Dict with the standard keys (numpy arrays); ``gt_visib_fract`` only when known.
    """
    return {
        field.name: getattr(result, field.name)
        for field in dataclasses.fields(result)
        if field.name != "source" and getattr(result, field.name) is not None
    }


def write_result(path: str | Path, result: Mapping[str, Any]) -> Path:
    """Write one image's result as a standard result pickle.

    Arrays (or torch tensors) are stored as numpy arrays, so the file is readable by gce's
    restricted unpickler and by the NOCS / AG-Pose evaluators. The standard keys are validated
    first; extra keys (``image_path``, ``gt_bboxes``, ...) are kept as given (tensors become
    numpy arrays) and should hold only numbers, strings, arrays and builtin containers.

    Args:
        path: Output file (parent folders are created).
        result: Dict with at least :data:`REQUIRED_KEYS`.

    Returns:
        The written path.

    Raises:
        UserError: The dict is not a valid result (see :func:`validate_result`).
    """
    path = Path(path)
    validated = validate_result(result, str(path))
    out: dict[str, Any] = {}
    for key, value in result.items():
        if hasattr(value, "detach"):
            value = value.detach().cpu().numpy()
        if key in _SHAPES and value is not None:
            value = _as_array(value, str(path), key)
        elif isinstance(value, np.ndarray) and value.dtype == object:
            raise UserError(
                f"{path}: key '{key}' is an object array, which the restricted unpickler cannot "
                "read back; store numbers or strings."
            )
        out[key] = value
    out["gt_handle_visibility"] = validated.gt_handle_visibility
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as handle:
        pickle.dump(out, handle, protocol=4)
    return path


def write_results(folder: str | Path, results: Sequence[tuple[str, Mapping[str, Any]]]) -> None:
    """Write several results, each to ``folder / <name>.pkl``.

    Args:
        folder: Output folder.
        results: ``(name, result dict)`` pairs; ``name`` may contain ``/`` for sub-folders
            (e.g. ``test_scene1/000000``).
    """
    for name, result in results:
        write_result(Path(folder) / f"{name}.pkl", result)
