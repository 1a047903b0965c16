"""``PoseMAP``: the NOCS / HouseCat6D protocol as a torchmetrics ``Metric``.

Validation and test of the pose task use it. Each ``update`` carries one or more images, each
with an *image key* (e.g. ``test_scene1/000000``) and a standard result dict
(docs/reference-behaviour.md#result-files). ``compute`` gathers the images of all processes, sorts
them by key (as ``gce evaluate`` sorts the files :func:`gce.metrics.results_io.write_result`
writes, ``<key>.pkl``) and runs :func:`gce.metrics.evaluate.evaluate_results`, so the numbers are
identical on 1 or N processes and equal to ``gce evaluate`` on the written result files.

States are flat 1-D float64 tensors in lists reduced by concatenation, so they sync under DDP
with any backend, also when a rank saw no image (torchmetrics then sends an empty tensor of the
metric's dtype, which is set to float64 too). Float arrays carry a per-image dtype code, so
float32 results are evaluated in float32 exactly as from a file; ids, key bytes and counts are
integers, exact in float64. An image key seen twice (``DistributedSampler``
pads the last batch by repeating samples) is counted once when its content is identical, with a
warning; different content under one key is an error.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torchmetrics import Metric
from torchmetrics.utilities import dim_zero_cat

from gce.errors import UserError
from gce.metrics.evaluate import EvaluationResult, evaluate_results
from gce.metrics.protocols import get_protocol
from gce.metrics.results_io import EvaluationWarning, ImageResult, validate_result

_FLOAT_FIELDS = ("gt_RTs", "gt_scales", "pred_RTs", "pred_scales", "pred_scores")
_DTYPE_CODES = {np.dtype(np.float32): 1, np.dtype(np.float64): 2}
_CODE_DTYPES = {1: np.float32, 2: np.float64}
_STATES = (
    "key_bytes",
    "key_length",
    "dtype_codes",
    "counts",
    "gt_class_ids",
    "gt_RTs",
    "gt_scales",
    "gt_handle_visibility",
    "pred_class_ids",
    "pred_RTs",
    "pred_scales",
    "pred_scores",
)


class PoseMAP(Metric):
    """Category-level pose mAP (IoU, n°m cm) of the NOCS / HouseCat6D protocol.

    Args:
        protocol: ``"nocs"`` or ``"housecat6d"``.
        iou: ``"legacy"`` (published numbers) or ``"corrected"``.
        degrees: Rotation thresholds (360 appended); default the protocol's.
        shifts_cm: Translation thresholds in cm (100 appended); default the protocol's.
        iou_thresholds: IoU thresholds; default the protocol's.
        check_ties: Report tie sensitivity (extra evaluations and a warning) in ``compute``.
        **kwargs: Passed to :class:`torchmetrics.Metric` (e.g. ``process_group``).

    Example:
        >>> metric = PoseMAP(protocol="housecat6d")
        >>> metric.update("test_scene1/000000", result_dict)  # doctest: +SKIP
        >>> metric.compute()["5deg2cm"]  # doctest: +SKIP
    """

    full_state_update = False
    higher_is_better = True
    is_differentiable = False

    def __init__(
        self,
        protocol: str = "housecat6d",
        iou: str = "legacy",
        degrees: Sequence[float] | None = None,
        shifts_cm: Sequence[float] | None = None,
        iou_thresholds: Sequence[float] | None = None,
        check_ties: bool = False,
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        self.protocol = get_protocol(protocol)
        if iou not in ("legacy", "corrected"):
            raise UserError(f"unknown IoU variant {iou!r}; use 'legacy' or 'corrected'.")
        self.iou = iou
        self.degrees = degrees
        self.shifts_cm = shifts_cm
        self.iou_thresholds = iou_thresholds
        self.check_ties = check_ties
        self.last_result: EvaluationResult | None = None
        for name in _STATES:
            self.add_state(name, default=[], dist_reduce_fx="cat")
        self.set_dtype(torch.float64)

    def update(
        self,
        keys: str | Sequence[str],
        results: Mapping[str, Any] | Sequence[Mapping[str, Any]],
    ) -> None:
        """Add images.

        Args:
            keys: One image key or a sequence of keys (unique per image across the dataset).
            results: One standard result dict or a sequence of them (numpy arrays or tensors).

        Raises:
            UserError: A result dict is invalid (missing key, wrong shape, bad RT row).
        """
        if isinstance(keys, str):
            keys, results = [keys], [results]  # type: ignore[list-item]
        if len(keys) != len(results):
            raise UserError(f"PoseMAP.update got {len(keys)} keys for {len(results)} results.")
        for key, result in zip(keys, results, strict=True):
            image = validate_result(result, f"image {key!r}", len(self.protocol.classes))
            encoded = np.frombuffer(str(key).encode("utf-8"), dtype=np.uint8).copy()
            codes = []
            for name in _FLOAT_FIELDS:
                array = getattr(image, name)
                codes.append(_DTYPE_CODES.get(array.dtype, 2))
            self._append("key_bytes", torch.from_numpy(encoded))
            self._append("key_length", torch.tensor([encoded.size], dtype=torch.int64))
            self._append("dtype_codes", torch.tensor(codes, dtype=torch.int64))
            counts = [image.gt_class_ids.size, image.pred_class_ids.size]
            self._append("counts", torch.tensor(counts, dtype=torch.int64))
            for name in ("gt_class_ids", "gt_handle_visibility", "pred_class_ids"):
                values = np.asarray(getattr(image, name)).astype(np.int64).ravel()
                self._append(name, torch.from_numpy(values))
            for name in _FLOAT_FIELDS:
                floats = np.asarray(getattr(image, name), dtype=np.float64).ravel()
                self._append(name, torch.from_numpy(floats))

    def _append(self, name: str, value: torch.Tensor) -> None:
        getattr(self, name).append(value.to(device=self.device, dtype=torch.float64))

    def _flat(self, name: str) -> np.ndarray:
        state = getattr(self, name)
        if isinstance(state, list):
            state = dim_zero_cat(state) if state else torch.zeros(0, dtype=torch.float64)
        return state.detach().cpu().numpy().ravel()

    def images(self) -> list[tuple[str, ImageResult]]:
        """The accumulated images as ``(key, ImageResult)``, sorted and de-duplicated."""
        key_bytes = self._flat("key_bytes").astype(np.uint8)
        key_length = self._flat("key_length").astype(np.int64)
        codes = self._flat("dtype_codes").astype(np.int64).reshape(-1, len(_FLOAT_FIELDS))
        counts = self._flat("counts").astype(np.int64).reshape(-1, 2)
        flat = {name: self._flat(name) for name in _STATES[4:]}
        offsets = dict.fromkeys(_STATES[4:], 0)
        widths = {"gt_RTs": 16, "gt_scales": 3, "pred_RTs": 16, "pred_scales": 3}
        images: dict[str, ImageResult] = {}
        duplicates = 0
        byte_start = 0
        for n in range(len(key_length)):
            key = bytes(key_bytes[byte_start : byte_start + key_length[n]]).decode("utf-8")
            byte_start += int(key_length[n])
            arrays = {}
            for name in _STATES[4:]:
                count = counts[n, 0] if name.startswith("gt") else counts[n, 1]
                size = count * widths.get(name, 1)
                values = flat[name][offsets[name] : offsets[name] + size]
                offsets[name] += size
                if name in _FLOAT_FIELDS:
                    dtype = _CODE_DTYPES[int(codes[n, _FLOAT_FIELDS.index(name)])]
                    values = values.astype(np.float64).astype(dtype)
                else:
                    values = values.astype(np.int64)
                shape = {16: (count, 4, 4), 3: (count, 3)}.get(widths.get(name, 1), (count,))
                arrays[name] = values.reshape(shape)
            image = ImageResult(source=f"image {key!r}", **arrays)
            if key in images:
                if not _same(images[key], image):
                    raise UserError(
                        f"PoseMAP: image key {key!r} was updated twice with different results; "
                        "image keys must be unique per image (use the frame's relative path)."
                    )
                duplicates += 1
                continue
            images[key] = image
        if duplicates:
            warnings.warn(
                f"PoseMAP: {duplicates} image(s) were seen more than once with identical "
                "results (a DistributedSampler pads by repeating samples); each is counted once.",
                EvaluationWarning,
                stacklevel=2,
            )
        return sorted(images.items(), key=lambda item: f"{item[0]}.pkl")

    def compute_result(self) -> EvaluationResult:
        """Evaluate (synced across processes, like ``compute``) and return the full result."""
        self.compute()
        assert self.last_result is not None
        return self.last_result

    def compute(self) -> dict[str, torch.Tensor]:
        """Mean metrics in percent, e.g. ``{"IoU25": ..., "5deg2cm": ...}`` (NaN kept).

        The full :class:`~gce.metrics.evaluate.EvaluationResult` (per-class APs, thresholds,
        tables) is kept in ``self.last_result``.
        """
        images = self.images()
        if not images:
            raise UserError("PoseMAP.compute called before any update: no images to evaluate.")
        self.last_result = evaluate_results(
            [image for _, image in images],
            self.protocol,
            self.iou,
            self.degrees,
            self.shifts_cm,
            self.iou_thresholds,
            check_ties=self.check_ties,
        )
        return {
            name: torch.tensor(values["mean"], dtype=torch.float64)
            for name, values in self.last_result.metrics(headline=True).items()
        }


def _same(a: ImageResult, b: ImageResult) -> bool:
    return all(
        np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True) for name in _STATES[4:]
    )
