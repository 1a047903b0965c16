"""Library entry point of the evaluation: score per-image results with a protocol.

Reproduces AG-Pose's ``compute_independent_mAP`` (docs/reference-behaviour.md#evaluation):
per-class greedy matching (:mod:`gce.metrics.matching`), all-points AP with float32 recall
(:mod:`gce.metrics.ap`), the mean over classes excluding background (an absent class counts
0, or NaN when it has predictions but no GT), 360° / 100 cm appended to the grids, and the pose
APs computed on the pairs matched at IoU 0.1 with the chosen IoU variant.

Use :func:`evaluate_path` for a folder of result pickles, :func:`evaluate_results` for results
already in memory.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gce.errors import UserError
from gce.metrics import matching
from gce.metrics.ap import average_precision
from gce.metrics.protocols import IOU_POSE_THRESHOLD, Protocol, get_protocol
from gce.metrics.results_io import EvaluationWarning, ImageResult, load_results, validate_result
from gce.metrics.visibility import VisibilityBreakdown, breakdown, check_edges

CURVE_IOU: tuple[float, ...] = tuple(round(0.01 * k, 2) for k in range(101))
"""Dense IoU grid of the curves: 0–1, step 0.01."""
CURVE_DEGREES: tuple[float, ...] = tuple(float(d) for d in range(61))
"""Dense rotation grid of the curves: 0–60°, step 1 (translation threshold 100 cm)."""
CURVE_SHIFTS: tuple[float, ...] = tuple(0.5 * k for k in range(21))
"""Dense translation grid of the curves: 0–10 cm, step 0.5 (rotation threshold 360°)."""

HEADLINE_POSE: tuple[tuple[float, float], ...] = ((5, 2), (5, 5), (10, 2), (10, 5), (10, 10))
"""The pose columns papers report, shown when on the grid."""
HEADLINE_IOU: tuple[float, ...] = (0.25, 0.5, 0.75)
"""The IoU columns papers report, shown when on the grid."""


def iou_metric_name(threshold: float) -> str:
    """Metric name of an IoU threshold, e.g. ``IoU25``."""
    return f"IoU{round(threshold * 100):d}"


def pose_metric_name(degrees: float, shift_cm: float) -> str:
    """Metric name of a pose threshold pair, e.g. ``5deg2cm``."""
    return f"{degrees:g}deg{shift_cm:g}cm"


@dataclasses.dataclass
class TieReport:
    """How much the headline metrics depend on the order of tied scores.

    Attributes:
        num_tied: Predictions whose score equals another prediction's score of the same class.
        metrics: Metric name → (reference, tied in input order first, tied in input order
            last) mean percentages.
    """

    num_tied: int
    metrics: dict[str, tuple[float, float, float]]

    def spread(self, name: str) -> float:
        """Absolute difference between the two alternative orders for one metric."""
        _, first, last = self.metrics[name]
        return abs(first - last)

    def message(self) -> str:
        """The warning text printed by ``gce evaluate``."""
        parts = [
            f"{name} {ref:.1f} (input order first {first:.1f}, last {last:.1f}, "
            f"spread {self.spread(name):.1f})"
            for name, (ref, first, last) in self.metrics.items()
        ]
        return (
            f"{self.num_tied} predictions share their score with another prediction of the "
            "same class, so the ranking depends on tie order (HouseCat6D oracle detections "
            "all score 1.0). gce keeps the reference order (numpy argsort reversed). Mean "
            "metrics under the two documented alternative orders: " + "; ".join(parts) + "."
        )


@dataclasses.dataclass
class Curves:
    """Mean and per-class AP on the dense grids (fractions).

    Attributes:
        iou_thresholds: IoU grid.
        iou_ap: (C+1, len(iou_thresholds)): classes then the mean row.
        degrees: Rotation grid (translation threshold 100 cm).
        rotation_ap: (C+1, len(degrees)).
        shifts_cm: Translation grid (rotation threshold 360°).
        translation_ap: (C+1, len(shifts_cm)).
    """

    iou_thresholds: tuple[float, ...]
    iou_ap: np.ndarray
    degrees: tuple[float, ...]
    rotation_ap: np.ndarray
    shifts_cm: tuple[float, ...]
    translation_ap: np.ndarray


@dataclasses.dataclass
class EvaluationResult:
    """APs of one result set under one protocol and IoU variant.

    Attributes:
        protocol: The protocol.
        iou_variant: ``"legacy"`` or ``"corrected"``.
        num_images: Number of images evaluated.
        iou_thresholds: IoU thresholds of ``iou_ap``.
        degrees: Rotation thresholds of ``pose_ap`` (360 appended).
        shifts_cm: Translation thresholds of ``pose_ap`` (100 appended).
        iou_ap: (C+1, n_iou) AP fractions: one row per class, then the mean row.
        pose_ap: (C+1, n_deg, n_shift) likewise.
        ties: Tie sensitivity report, when scores tie.
        curves: Dense-grid curves, when asked for.
        visibility: APs per visible-fraction bin (:mod:`gce.metrics.visibility`), when asked
            for (it says why when the results carry no visibility).
    """

    protocol: Protocol
    iou_variant: str
    num_images: int
    iou_thresholds: tuple[float, ...]
    degrees: tuple[float, ...]
    shifts_cm: tuple[float, ...]
    iou_ap: np.ndarray
    pose_ap: np.ndarray
    ties: TieReport | None = None
    curves: Curves | None = None
    visibility: VisibilityBreakdown | None = None

    @property
    def classes(self) -> tuple[str, ...]:
        """Class names in row order (the mean row follows)."""
        return self.protocol.classes

    def metric_names(self, headline: bool = False) -> list[str]:
        """Names of the metrics, IoU first then pose.

        Args:
            headline: Only the columns papers report (IoU25/50/75, 5°2cm, 5°5cm, 10°2cm,
                10°5cm, 10°10cm) that are on the grid; every grid entry when none are.

        Returns:
            Metric names such as ``IoU25`` or ``5deg2cm``.
        """
        ious = [t for t in self.iou_thresholds if not headline or t in HEADLINE_IOU]
        pairs = [(d, s) for d in self.degrees[:-1] for s in self.shifts_cm[:-1]]
        if headline:
            chosen = [p for p in HEADLINE_POSE if p in pairs]
            pairs = chosen or pairs
        names = [iou_metric_name(t) for t in dict.fromkeys(ious)]
        return names + [pose_metric_name(d, s) for d, s in pairs]

    def ap_row(self, name: str) -> np.ndarray:
        """(C+1,) AP fractions of one metric: classes then the mean."""
        for t, threshold in enumerate(self.iou_thresholds):
            if iou_metric_name(threshold) == name:
                return self.iou_ap[:, t]
        for d, degree in enumerate(self.degrees):
            for s, shift in enumerate(self.shifts_cm):
                if pose_metric_name(degree, shift) == name:
                    return self.pose_ap[:, d, s]
        raise KeyError(name)

    def metrics(self, headline: bool = False) -> dict[str, dict[str, Any]]:
        """Percentages: ``{name: {"mean": pct, "per_class": {class: pct}}}`` (NaN kept)."""
        out = {}
        for name in self.metric_names(headline):
            row = self.ap_row(name) * 100
            out[name] = {
                "mean": float(row[-1]),
                "per_class": {c: float(v) for c, v in zip(self.classes, row[:-1], strict=True)},
            }
        return out

    def binned_metrics(self, headline: bool = False) -> list[dict[str, Any]] | None:
        """Per visibility bin: ``{"bin", "num_gt", "metrics": {name: {"mean", "per_class"}}}``.

        None when no breakdown was asked for or the results carry no visibility.
        """
        vis = self.visibility
        if vis is None or vis.absent is not None:
            return None
        assert vis.iou_ap is not None and vis.pose_ap is not None and vis.num_gt is not None
        out = []
        for b, label in enumerate(vis.labels):
            binned = dataclasses.replace(
                self, iou_ap=vis.iou_ap[b], pose_ap=vis.pose_ap[b], visibility=None
            )
            out.append(
                {
                    "bin": label,
                    "num_gt": int(vis.num_gt[b].sum()),
                    "num_gt_per_class": {
                        c: int(n) for c, n in zip(self.classes, vis.num_gt[b], strict=True)
                    },
                    "metrics": binned.metrics(headline),
                }
            )
        return out

    def to_json(self) -> dict[str, Any]:
        """The ``metrics.json`` document (NaN becomes None, written as ``null``)."""
        document = self._json()
        if self.visibility is not None:
            by = self.visibility.to_json()
            if self.visibility.absent is None:
                by["metrics"] = self.binned_metrics()
            document["by_visibility"] = _nan_to_none(by)
        return document

    def _json(self) -> dict[str, Any]:
        return _nan_to_none(
            {
                "protocol": self.protocol.name,
                "iou": self.iou_variant,
                "classes": list(self.classes),
                "thresholds": {
                    "iou": list(self.iou_thresholds),
                    "degrees": list(self.degrees),
                    "shifts_cm": list(self.shifts_cm),
                },
                "ap": {"iou": self.iou_ap.tolist(), "pose": self.pose_ap.tolist()},
                "metrics": self.metrics(),
            }
        )


def _nan_to_none(value: Any) -> Any:
    if isinstance(value, float):
        return None if math.isnan(value) or math.isinf(value) else value
    if isinstance(value, dict):
        return {k: _nan_to_none(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_nan_to_none(v) for v in value]
    return value


def _class_aps(
    classes: Sequence[matching.ClassMatches], tie_break: matching.TieBreak, pose: bool
) -> np.ndarray:
    """Per-class AP rows with the reference's BG row 0 and mean row appended."""
    rows = []
    for m in classes:
        tp, scores, keys, num_gt = (
            (m.pose_tp, m.pose_scores, m.pose_keys, m.pose_num_gt)
            if pose
            else (m.iou_tp, m.scores, m.keys, m.num_gt)
        )
        order = matching.score_order(scores, keys, tie_break)
        rows.append(average_precision(tp, scores, num_gt, order))
    return np.stack([np.zeros(rows[0].shape), *rows, np.zeros(rows[0].shape)])


def _iou_table(aps: np.ndarray) -> np.ndarray:
    aps[-1, :] = np.mean(aps[1:-1, :], axis=0)  # axis-0 mean, as the reference
    return aps[1:]


def _pose_table(aps: np.ndarray) -> np.ndarray:
    for k in range(aps.shape[1]):
        aps[-1, k] = np.mean(aps[1:-1, k])  # 1-D mean per threshold, as the reference
    return aps[1:]


def _run(
    blocks: Sequence[matching.Block],
    protocol: Protocol,
    variant: str,
    iou_thresholds: Sequence[float],
    pose_thresholds: Sequence[tuple[float, float]],
    tie_break: matching.TieBreak,
) -> tuple[np.ndarray, np.ndarray, list[matching.ClassMatches]]:
    taus = list(dict.fromkeys([*map(float, iou_thresholds), IOU_POSE_THRESHOLD]))
    pairs = list(dict.fromkeys((float(d), float(s)) for d, s in pose_thresholds))
    per_class = matching.match_blocks(
        blocks, len(protocol.classes), variant, taus, pairs, tie_break
    )
    iou_full = _iou_table(_class_aps(per_class, tie_break, pose=False))
    pose_full = _pose_table(_class_aps(per_class, tie_break, pose=True))
    iou = iou_full[:, [taus.index(float(t)) for t in iou_thresholds]]
    pose = pose_full[:, [pairs.index((float(d), float(s))) for d, s in pose_thresholds]]
    return iou, pose, per_class


def _count_tied(per_class: Sequence[matching.ClassMatches]) -> int:
    tied = 0
    for m in per_class:
        _, counts = np.unique(m.scores, return_counts=True)
        tied += int(counts[counts > 1].sum())
    return tied


def _grid(values: Sequence[float] | None, default: Sequence[float], what: str) -> tuple:
    chosen = tuple(float(v) for v in (default if values is None else values))
    if any(not math.isfinite(v) or v < 0 for v in chosen):
        raise UserError(f"{what} thresholds must be finite and non-negative, got {chosen}.")
    return chosen


def evaluate_results(
    results: Sequence[ImageResult | Mapping[str, Any]],
    protocol: str | Protocol,
    iou: str = "legacy",
    degrees: Sequence[float] | None = None,
    shifts_cm: Sequence[float] | None = None,
    iou_thresholds: Sequence[float] | None = None,
    curves: bool = False,
    check_ties: bool = True,
    blocks: Sequence[matching.Block] | None = None,
    visibility_bins: Sequence[float] | None = None,
) -> EvaluationResult:
    """Score per-image results with a protocol and one IoU variant.

    Args:
        results: Per-image results, in evaluation order (validated :class:`ImageResult` or
            standard result dicts).
        protocol: ``"nocs"``, ``"housecat6d"`` or a :class:`Protocol`.
        iou: ``"legacy"`` (axis-0, what published numbers use) or ``"corrected"`` (true
            per-axis extents, as CATRE). Also used for the IoU-0.1 pose pre-filter.
        degrees: Rotation thresholds (360 is appended); default the protocol's.
        shifts_cm: Translation thresholds in cm (100 is appended); default the protocol's.
        iou_thresholds: IoU thresholds; default the protocol's. The IoU-0.1 matches of the pose
            pre-filter are computed even when 0.1 is not on this grid (the reference asserts).
        curves: Also compute the dense-grid curves (IoU 0–1, 0–60°, 0–10 cm).
        check_ties: When scores tie, also evaluate the two alternative tie orders and attach a
            :class:`TieReport` (and emit an :class:`EvaluationWarning`).
        blocks: Pre-computed blocks (from :func:`gce.metrics.matching.build_blocks` with this
            variant), to share the pair geometry between variants.
        visibility_bins: Bin edges of a breakdown by the GT's visible fraction (e.g.
            ``(0, 0.3, 0.6, 1)``, :mod:`gce.metrics.visibility`); None: no breakdown.

    Returns:
        The :class:`EvaluationResult`.

    Raises:
        UserError: Unknown protocol / variant, bad thresholds, or invalid result dicts.
    """
    protocol = get_protocol(protocol)
    if iou not in ("legacy", "corrected"):
        raise UserError(f"unknown IoU variant {iou!r}; use 'legacy' or 'corrected'.")
    checked = [
        r
        if isinstance(r, ImageResult)
        else validate_result(r, f"<result {k}>", len(protocol.classes))
        for k, r in enumerate(results)
    ]
    if not checked:
        raise UserError("no results to evaluate: the result list is empty.")
    degree_list = (*_grid(degrees, protocol.degrees, "degree"), 360.0)
    shift_list = (*_grid(shifts_cm, protocol.shifts_cm, "shift"), 100.0)
    iou_list = _grid(iou_thresholds, protocol.iou_thresholds, "IoU")
    edges = None if visibility_bins is None else check_edges(visibility_bins)
    if blocks is None:
        blocks = matching.build_blocks(checked, protocol, [iou])
    grid = [(d, s) for d in degree_list for s in shift_list]
    shape = (len(protocol.classes) + 1, len(degree_list), len(shift_list))

    curve_taus = list(CURVE_IOU) if curves else []
    curve_pairs = (
        [(d, 100.0) for d in CURVE_DEGREES] + [(360.0, s) for s in CURVE_SHIFTS] if curves else []
    )
    iou_ap, pose_ap, per_class = _run(
        blocks, protocol, iou, [*iou_list, *curve_taus], [*grid, *curve_pairs], "reference"
    )
    result = EvaluationResult(
        protocol=protocol,
        iou_variant=iou,
        num_images=len(checked),
        iou_thresholds=iou_list,
        degrees=degree_list,
        shifts_cm=shift_list,
        iou_ap=iou_ap[:, : len(iou_list)],
        pose_ap=pose_ap[:, : len(grid)].reshape(shape),
    )
    if curves:
        n_rot = len(CURVE_DEGREES)
        result.curves = Curves(
            iou_thresholds=CURVE_IOU,
            iou_ap=iou_ap[:, len(iou_list) :],
            degrees=CURVE_DEGREES,
            rotation_ap=pose_ap[:, len(grid) : len(grid) + n_rot],
            shifts_cm=CURVE_SHIFTS,
            translation_ap=pose_ap[:, len(grid) + n_rot :],
        )
    if edges is not None:
        taus = list(dict.fromkeys([*iou_list, *curve_taus, IOU_POSE_THRESHOLD]))
        pairs = list(dict.fromkeys([*grid, *curve_pairs]))
        result.visibility = breakdown(
            per_class,
            checked,
            edges,
            [taus.index(t) for t in iou_list],
            [pairs.index(p) for p in grid],
            (len(degree_list), len(shift_list)),
        )
    num_tied = _count_tied(per_class)
    if check_ties and num_tied:
        alternatives = []
        for tie_break in ("input_first", "input_last"):
            alt_iou, alt_pose, _ = _run(blocks, protocol, iou, iou_list, grid, tie_break)
            alternatives.append(
                dataclasses.replace(result, iou_ap=alt_iou, pose_ap=alt_pose.reshape(shape))
            )
        result.ties = TieReport(
            num_tied=num_tied,
            metrics={
                name: (
                    float(result.ap_row(name)[-1] * 100),
                    float(alternatives[0].ap_row(name)[-1] * 100),
                    float(alternatives[1].ap_row(name)[-1] * 100),
                )
                for name in result.metric_names(headline=True)
            },
        )
        warnings.warn(result.ties.message(), EvaluationWarning, stacklevel=2)
    return result


def evaluate_path(
    path: str | Path,
    protocol: str | Protocol,
    iou: Sequence[str] | str | None = None,
    degrees: Sequence[float] | None = None,
    shifts_cm: Sequence[float] | None = None,
    iou_thresholds: Sequence[float] | None = None,
    curves: bool = False,
    check_ties: bool = True,
    visibility_bins: Sequence[float] | None = None,
) -> list[EvaluationResult]:
    """Score a folder of result pickles (searched recursively, sorted by path) or one file.

    Args:
        path: Folder or ``.pkl`` file.
        protocol: ``"nocs"`` or ``"housecat6d"`` (or a :class:`Protocol`).
        iou: One variant, several, or None for the protocol's defaults (``housecat6d``
            reports both ``legacy`` and ``corrected``).
        degrees: See :func:`evaluate_results`.
        shifts_cm: See :func:`evaluate_results`.
        iou_thresholds: See :func:`evaluate_results`.
        curves: See :func:`evaluate_results`.
        check_ties: See :func:`evaluate_results`.
        visibility_bins: See :func:`evaluate_results`.

    Returns:
        One :class:`EvaluationResult` per IoU variant.
    """
    protocol = get_protocol(protocol)
    if iou is None:
        variants = list(protocol.iou_variants)
    else:
        variants = [iou] if isinstance(iou, str) else list(iou)
    for variant in variants:
        if variant not in ("legacy", "corrected"):
            raise UserError(f"unknown IoU variant {variant!r}; use 'legacy' or 'corrected'.")
    results = load_results(path, len(protocol.classes))
    blocks = matching.build_blocks(results, protocol, variants)
    return [
        evaluate_results(
            results,
            protocol,
            variant,
            degrees,
            shifts_cm,
            iou_thresholds,
            curves=curves,
            check_ties=check_ties,
            blocks=blocks,
            visibility_bins=visibility_bins,
        )
        for variant in variants
    ]
