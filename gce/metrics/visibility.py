"""Every metric broken down by the GT's visible fraction (``gce evaluate --by visibility``).

A GT's visible fraction is BOP's ``visib_fract`` (visible mask pixels over the pixels of its
unoccluded render), stored per image as the optional result entry ``gt_visib_fract``
(SynthCat writes it; see ``docs/evaluation.md``). Bins are half-open ``[lo, hi)`` except the
last, which is closed (default ``[0, 0.3)``, ``[0.3, 0.6)``, ``[0.6, 1]``).

The breakdown follows COCO's area-range convention (``pycocotools`` ``cocoeval.py``
``evaluateImg``: GT outside the range are ignored, and so are the detections matched to them)
on top of the protocol's own matching, which is computed once and never redone per bin:

* the recall denominator of a bin counts the class's GT in the bin (for the pose APs, the
  IoU-0.1-matched GT in the bin, as the protocol's pose recall does);
* a prediction matched at a threshold is a TP of its GT's bin and ignored in the others;
* an unmatched prediction (there is no predicted visibility) is charged to the bin of the
  same-class GT of its image it overlaps most (largest 3D IoU > 0): a duplicate or a poor box
  of that object. One that overlaps no GT of its class is a false positive in *every* bin.
  For the pose APs an unmatched candidate is charged to the GT it matched at IoU 0.1.
* AP per class and bin as the protocol computes it (:func:`gce.metrics.ap.average_precision`,
  the ignored predictions removed from the ranking); a class without GT in a bin is NaN there
  and the bin's mean is over the classes with GT in the bin (COCO's ``-1`` entries).

Because the matching is the protocol's, bins partition the protocol's TPs; with one bin
``[0, 1]`` the table equals the unbinned one. Results without ``gt_visib_fract`` (older files,
other methods' files, datasets that do not give it) still evaluate; the breakdown then says why
it is absent.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from gce.errors import UserError
from gce.metrics import matching
from gce.metrics.ap import average_precision
from gce.metrics.results_io import ImageResult

DEFAULT_BINS: tuple[float, ...] = (0.0, 0.3, 0.6, 1.0)
"""Bin edges of the default breakdown: [0, 0.3), [0.3, 0.6), [0.6, 1]."""

KEY_STRIDE = 1 << 20
"""The ``key_stride`` of :func:`gce.metrics.matching.match_blocks` (GT key = image · stride + g)."""


def check_edges(edges: Sequence[float]) -> tuple[float, ...]:
    """Validate bin edges: at least two, strictly increasing, inside [0, 1].

    Raises:
        UserError: Naming the problem and an example.
    """
    chosen = tuple(float(e) for e in edges)
    if (
        len(chosen) < 2
        or any(not math.isfinite(e) or not 0 <= e <= 1 for e in chosen)
        or any(b <= a for a, b in itertools.pairwise(chosen))
    ):
        raise UserError(
            f"visibility bin edges {list(chosen)} must be at least two increasing numbers in "
            "[0, 1], e.g. 0,0.3,0.6,1."
        )
    return chosen


def bin_labels(edges: Sequence[float]) -> list[str]:
    """``[lo, hi)`` labels, the last closed: ``[0, 0.3)``, ``[0.3, 0.6)``, ``[0.6, 1]``."""
    last = len(edges) - 2
    return [f"[{edges[b]:g}, {edges[b + 1]:g}{']' if b == last else ')'}" for b in range(last + 1)]


def bin_of(values: np.ndarray, edges: Sequence[float]) -> np.ndarray:
    """Bin index of each visible fraction (-1 outside the edges)."""
    values = np.asarray(values, dtype=np.float64)
    index = np.searchsorted(np.asarray(edges), values, side="right") - 1
    index[values == edges[-1]] = len(edges) - 2  # the last bin is closed
    index[(values < edges[0]) | (values > edges[-1]) | np.isnan(values)] = -1
    return index


def gt_visibility(results: Sequence[ImageResult]) -> tuple[list[np.ndarray] | None, str | None]:
    """Per-image visible fractions, or None and the reason they are unavailable."""
    lacking = [r.source for r in results if r.gt_visib_fract is None and len(r.gt_class_ids) > 0]
    if lacking:
        return None, (
            f"no visibility data: {len(lacking)} of {len(results)} result files have GT but no "
            f"'gt_visib_fract' entry (e.g. {lacking[0]}). Only datasets that record each GT's "
            "visible fraction (SynthCat) provide it; real HouseCat6D / NOCS labels do not."
        )
    return [
        np.zeros(0) if r.gt_visib_fract is None else np.asarray(r.gt_visib_fract, np.float64)
        for r in results
    ], None


def key_bins(keys: np.ndarray, visib: Sequence[np.ndarray], edges: Sequence[float]) -> np.ndarray:
    """Bin index of each GT key (``image * KEY_STRIDE + gt_index``); -1 stays -1."""
    keys = np.asarray(keys, dtype=np.int64)
    out = np.full(keys.shape, -1, dtype=np.int64)
    valid = keys >= 0
    if not valid.any():
        return out
    offsets = np.cumsum([0] + [len(v) for v in visib])
    flat = np.concatenate([np.asarray(v, np.float64) for v in visib]) if visib else np.zeros(0)
    image, gt = keys[valid] // KEY_STRIDE, keys[valid] % KEY_STRIDE
    out[valid] = bin_of(flat[offsets[image] + gt], edges)
    return out


def masked_ap(
    tp: np.ndarray, keep: np.ndarray, scores: np.ndarray, num_gt: int, order: np.ndarray
) -> np.ndarray:
    """AP per threshold of the kept predictions only (the protocol's AP otherwise).

    Args:
        tp: (T, N) bool TPs.
        keep: (T, N) bool, predictions counted at threshold t.
        scores: (N,) scores.
        num_gt: Recall denominator.
        order: Ranking of the N predictions (the protocol's).

    Returns:
        (T,) APs.
    """
    out = np.empty(tp.shape[0])
    for t in range(tp.shape[0]):
        selected = order[keep[t, order]]
        ranked = np.arange(selected.size)
        out[t] = average_precision(tp[t : t + 1, selected], scores[selected], num_gt, ranked)[0]
    return out


@dataclasses.dataclass
class VisibilityBreakdown:
    """APs per visible-fraction bin, or why there are none.

    Attributes:
        edges: Bin edges.
        absent: Why there is no breakdown (None when there is one).
        iou_ap: (B, C+1, n_iou) AP fractions per bin: classes, then the mean over the classes
            with GT in the bin (NaN where a class has no GT in the bin).
        pose_ap: (B, C+1, n_deg, n_shift) likewise.
        num_gt: (B, C) GT counts per bin and class.
    """

    edges: tuple[float, ...]
    absent: str | None = None
    iou_ap: np.ndarray | None = None
    pose_ap: np.ndarray | None = None
    num_gt: np.ndarray | None = None

    @property
    def labels(self) -> list[str]:
        """The bin labels."""
        return bin_labels(self.edges)

    def to_json(self) -> dict[str, Any]:
        """The ``by_visibility`` entry of ``metrics.json`` (arrays as lists; NaN kept)."""
        out: dict[str, Any] = {"edges": list(self.edges), "bins": self.labels}
        if self.absent is not None:
            out["absent"] = self.absent
            return out
        assert self.num_gt is not None and self.iou_ap is not None and self.pose_ap is not None
        out["num_gt"] = self.num_gt.tolist()
        out["ap"] = {"iou": self.iou_ap.tolist(), "pose": self.pose_ap.tolist()}
        return out


def _class_bin_aps(
    m: matching.ClassMatches,
    visib: Sequence[np.ndarray],
    edges: Sequence[float],
    rows_iou: Sequence[int],
    rows_pose: Sequence[int],
    tie_break: matching.TieBreak,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(B, n_iou), (B, n_pose) APs and (B,) GT counts of one class."""
    count = len(edges) - 1
    gt_bins = key_bins(m.gt_keys, visib, edges)
    pose_gt_bins = key_bins(m.pose_gt_keys, visib, edges)
    iou_owner = key_bins(m.iou_owner[list(rows_iou)], visib, edges)
    pose_owner = key_bins(m.pose_owner[list(rows_pose)], visib, edges)
    iou_tp, pose_tp = m.iou_tp[list(rows_iou)], m.pose_tp[list(rows_pose)]
    iou_order = matching.score_order(m.scores, m.keys, tie_break)
    pose_order = matching.score_order(m.pose_scores, m.pose_keys, tie_break)
    iou = np.full((count, len(rows_iou)), np.nan)
    pose = np.full((count, len(rows_pose)), np.nan)
    num_gt = np.zeros(count, dtype=np.int64)
    for b in range(count):
        num_gt[b] = int(np.count_nonzero(gt_bins == b))
        if num_gt[b] == 0:
            continue
        keep = (m.iou_owner[list(rows_iou)] < 0) | (iou_owner == b)
        iou[b] = masked_ap(iou_tp, keep, m.scores, int(num_gt[b]), iou_order)
        pose_keep = pose_owner == b
        pose[b] = masked_ap(
            pose_tp, pose_keep, m.pose_scores, int(np.count_nonzero(pose_gt_bins == b)), pose_order
        )
    return iou, pose, num_gt


def breakdown(
    per_class: Sequence[matching.ClassMatches],
    results: Sequence[ImageResult],
    edges: Sequence[float],
    rows_iou: Sequence[int],
    rows_pose: Sequence[int],
    pose_shape: tuple[int, int],
    tie_break: matching.TieBreak = "reference",
) -> VisibilityBreakdown:
    """The per-bin APs of a matched result set.

    Args:
        per_class: :func:`gce.metrics.matching.match_blocks` output (stride :data:`KEY_STRIDE`).
        results: The evaluated results, in evaluation order.
        edges: Bin edges (:func:`check_edges`).
        rows_iou: Rows of ``iou_tp`` of the reported IoU thresholds.
        rows_pose: Rows of ``pose_tp`` of the reported (degree, shift) grid, degree-major.
        pose_shape: (n_deg, n_shift).
        tie_break: Score tie order.

    Returns:
        The breakdown (``absent`` set when the results carry no visibility).
    """
    edges = check_edges(edges)
    visib, absent = gt_visibility(results)
    if visib is None:
        return VisibilityBreakdown(edges, absent=absent)
    count, classes = len(edges) - 1, len(per_class)
    iou = np.full((count, classes + 1, len(rows_iou)), np.nan)
    pose = np.full((count, classes + 1, len(rows_pose)), np.nan)
    num_gt = np.zeros((count, classes), dtype=np.int64)
    for c, m in enumerate(per_class):
        iou[:, c], pose[:, c], num_gt[:, c] = _class_bin_aps(
            m, visib, edges, rows_iou, rows_pose, tie_break
        )
    with np.errstate(all="ignore"):
        for b in range(count):
            present = num_gt[b] > 0
            if present.any():
                iou[b, -1] = np.mean(iou[b, :-1][present], axis=0)
                pose[b, -1] = np.mean(pose[b, :-1][present], axis=0)
    return VisibilityBreakdown(
        edges,
        iou_ap=iou,
        pose_ap=pose.reshape(count, classes + 1, *pose_shape),
        num_gt=num_gt,
    )


__all__ = [
    "DEFAULT_BINS",
    "VisibilityBreakdown",
    "bin_labels",
    "bin_of",
    "breakdown",
    "check_edges",
    "gt_visibility",
    "key_bins",
    "masked_ap",
]
