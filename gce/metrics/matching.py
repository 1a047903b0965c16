"""Per-class pair geometry and greedy matching of the NOCS protocol, vectorised.

docs/reference-behaviour.md#protocol-steps, steps 1–7. Each image's predictions and GTs are split by
class into *blocks*. For every same-class (prediction, GT) pair the 3D IoU (float32, per IoU
variant) and the pose errors (degrees, cm; float64) are computed once, batched over the whole
result set with the reference's arithmetic (:mod:`gce.geometry.boxes`; stacked ``matmul`` /
``dot`` run the same BLAS calls as the reference's per-pair code, so values are bit-identical).

Matching is greedy in score order, one prediction at a time, vectorised over thresholds:

* IoU: a prediction scans GTs in ``argsort(iou)[::-1]`` order and takes the first unmatched GT
  with ``iou > τ`` (strict). This equals the reference's break-at-``iou < τ`` loop, NaN
  included, because the scan order is descending.
* Pose: only predictions and GTs matched at IoU 0.1 enter; a prediction scans GTs in ascending
  ``θ + shift`` and takes the first unmatched GT with ``θ ≤ d`` and ``shift ≤ s`` (inclusive;
  NaN passes, as ``NaN > d`` is false).

The score order inside an image is numpy's default ``np.argsort(scores)[::-1]`` (ties included)
unless an alternative tie order is asked for (used only to report tie sensitivity).
"""

from __future__ import annotations

import dataclasses
from collections import defaultdict
from collections.abc import Sequence
from typing import Literal, cast

import numpy as np

from gce.geometry import boxes
from gce.metrics.protocols import IOU_POSE_THRESHOLD, Protocol
from gce.metrics.results_io import ImageResult

TieBreak = Literal["reference", "input_first", "input_last"]
"""How tied scores are ordered: numpy's argsort reversed (the reference), or stably with
tied predictions in input order first (``input_first``) or in reverse input order
(``input_last``)."""


@dataclasses.dataclass
class Block:
    """One image's predictions and GTs of one class, with their pair geometry.

    Attributes:
        image: Index of the image in the evaluated sequence.
        class_id: Class id (1..C).
        gt_index: (G,) indices into the image's GT arrays, input order.
        pred_index: (P,) indices into the image's prediction arrays, input order.
        scores: (P,) prediction scores in input order (file dtype).
        iou: IoU variant → (P, G) float32 IoU matrix (rows in input order).
        iou_scan: IoU variant → (P, G) GT scan order per prediction, ``argsort(row)[::-1]``.
        errors: (P, G, 2) float64 rotation error (degrees) and translation error (cm).
    """

    image: int
    class_id: int
    gt_index: np.ndarray
    pred_index: np.ndarray
    scores: np.ndarray
    iou: dict[str, np.ndarray]
    iou_scan: dict[str, np.ndarray]
    errors: np.ndarray


def _dtype_key(result: ImageResult) -> tuple[str, ...]:
    return tuple(
        str(a.dtype) for a in (result.pred_RTs, result.pred_scales, result.gt_RTs, result.gt_scales)
    )


def _pair_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise ``a[n].dot(b[n])`` through the same BLAS dot the reference's 1-D ``.dot`` uses."""
    return np.matmul(a[:, None, :], b[:, :, None])[:, 0, 0]


def _rotation_parts(RTs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scale-free rotations ``R / cbrt(det R)``, their y axes ``R @ [0,1,0]`` and translations."""
    linear = RTs[:, :3, :3]
    with np.errstate(invalid="ignore", divide="ignore"):
        rotations = linear / np.cbrt(np.linalg.det(linear))[:, None, None]
    y_axes = np.matmul(rotations, np.array([0, 1, 0]))
    return rotations, y_axes, RTs[:, :3, 3]


def _pose_errors(
    pred_RTs: np.ndarray, gt_RTs: np.ndarray, pp: np.ndarray, gg: np.ndarray, sym: np.ndarray
) -> np.ndarray:
    """AG-Pose ``compute_RT_degree_cm_symmetry`` for pairs (pred ``pp[n]``, GT ``gg[n]``)."""
    r_pred, y_pred, t_pred = _rotation_parts(pred_RTs)
    r_gt, y_gt, t_gt = _rotation_parts(gt_RTs)
    out = np.empty((len(pp), 2))
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        if sym.any():
            y1, y2 = y_pred[pp[sym]], y_gt[gg[sym]]
            norms = np.sqrt(_pair_dot(y1, y1)) * np.sqrt(_pair_dot(y2, y2))
            theta = np.arccos(_pair_dot(y1, y2) / norms)  # unclipped, as the reference
            out[sym, 0] = theta * (180 / np.pi)
        asym = ~sym
        if asym.any():
            relative = np.matmul(r_pred[pp[asym]], np.swapaxes(r_gt[gg[asym]], -1, -2))
            cos = (np.trace(relative, axis1=-2, axis2=-1) - 1) / 2
            theta = np.arccos(np.clip(cos, -1.0, 1.0))
            out[asym, 0] = theta * (180 / np.pi)
        diff = t_pred[pp] - t_gt[gg]
        out[:, 1] = np.sqrt(_pair_dot(diff, diff)) * 100
    return out


def _pair_ious(
    pred_RTs: np.ndarray,
    pred_scales: np.ndarray,
    gt_RTs: np.ndarray,
    gt_scales: np.ndarray,
    pp: np.ndarray,
    gg: np.ndarray,
    sym: np.ndarray,
    variant: boxes.IoUVariant,
) -> np.ndarray:
    """NOCS ``compute_3d_iou_new`` for pairs, stored as float32 as the reference's matrix."""
    out = np.zeros(len(pp), dtype=np.float32)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        gt_min, gt_max = boxes.box_extents(gt_RTs, gt_scales, variant)
        asym = ~sym
        if asym.any():
            pred_min, pred_max = boxes.box_extents(pred_RTs, pred_scales, variant)
            a_p, a_g = pp[asym], gg[asym]
            out[asym] = boxes.iou_from_extents(
                pred_min[a_p], pred_max[a_p], gt_min[a_g], gt_max[a_g]
            )
        if sym.any():
            needed, inverse = np.unique(pp[sym], return_inverse=True)
            rot_min, rot_max = boxes.symmetric_box_extents(
                pred_RTs[needed], pred_scales[needed], variant
            )
            s_g = gg[sym]
            ious = boxes.iou_from_extents(
                rot_min[inverse], rot_max[inverse], gt_min[s_g][:, None], gt_max[s_g][:, None]
            )
            out[sym] = boxes.max_over_rotations(ious)
    return out


def build_blocks(
    results: Sequence[ImageResult], protocol: Protocol, variants: Sequence[str]
) -> list[Block]:
    """Split results into per-class blocks and compute their pair IoUs and pose errors.

    Args:
        results: Validated per-image results, in evaluation order.
        protocol: The protocol (classes, symmetric classes, handle class).
        variants: IoU variants to compute (``"legacy"``, ``"corrected"``).

    Returns:
        Blocks in (image, class id) order; blocks with neither GT nor prediction are skipped.
    """
    names = protocol.synset_names
    groups: dict[tuple[str, ...], list[int]] = defaultdict(list)
    for index, result in enumerate(results):
        groups[_dtype_key(result)].append(index)
    blocks: dict[int, list[Block]] = {}
    for images in groups.values():
        pred_offset = np.cumsum([0] + [len(results[i].pred_class_ids) for i in images])
        gt_offset = np.cumsum([0] + [len(results[i].gt_class_ids) for i in images])
        group_blocks: list[Block] = []
        pp_parts, gg_parts, sym_parts = [], [], []
        for slot, index in enumerate(images):
            result = results[index]
            per_image = []
            for class_id in range(1, len(names)):
                gt_index = np.flatnonzero(result.gt_class_ids == class_id)
                pred_index = np.flatnonzero(result.pred_class_ids == class_id)
                if gt_index.size == 0 and pred_index.size == 0:
                    continue
                name = names[class_id]
                if name in protocol.symmetric:
                    sym = np.ones(gt_index.size, dtype=bool)
                elif name == protocol.handle_class:
                    sym = result.gt_handle_visibility[gt_index] == 0
                else:
                    sym = np.zeros(gt_index.size, dtype=bool)
                pp_parts.append(np.repeat(pred_index + pred_offset[slot], gt_index.size))
                gg_parts.append(np.tile(gt_index + gt_offset[slot], pred_index.size))
                sym_parts.append(np.tile(sym, pred_index.size))
                per_image.append(
                    Block(
                        image=index,
                        class_id=class_id,
                        gt_index=gt_index,
                        pred_index=pred_index,
                        scores=result.pred_scores[pred_index],
                        iou={},
                        iou_scan={},
                        errors=np.zeros((pred_index.size, gt_index.size, 2)),
                    )
                )
            blocks[index] = per_image
            group_blocks.extend(per_image)
        if not pp_parts:
            continue
        pp = np.concatenate(pp_parts).astype(np.intp)
        gg = np.concatenate(gg_parts).astype(np.intp)
        sym = np.concatenate(sym_parts).astype(bool)
        pred_RTs = np.concatenate([results[i].pred_RTs for i in images])
        pred_scales = np.concatenate([results[i].pred_scales for i in images])
        gt_RTs = np.concatenate([results[i].gt_RTs for i in images])
        gt_scales = np.concatenate([results[i].gt_scales for i in images])
        errors = _pose_errors(pred_RTs, gt_RTs, pp, gg, sym)
        ious = {
            v: _pair_ious(
                pred_RTs, pred_scales, gt_RTs, gt_scales, pp, gg, sym, cast(boxes.IoUVariant, v)
            )
            for v in variants
        }
        start = 0
        for block in group_blocks:
            shape = (block.pred_index.size, block.gt_index.size)
            stop = start + shape[0] * shape[1]
            block.errors = errors[start:stop].reshape(*shape, 2)
            for v in variants:
                block.iou[v] = ious[v][start:stop].reshape(shape)
                block.iou_scan[v] = np.argsort(block.iou[v], axis=1)[:, ::-1]
            start = stop
    return [block for index in range(len(results)) for block in blocks.get(index, [])]


def score_order(scores: np.ndarray, keys: np.ndarray, tie_break: TieBreak) -> np.ndarray:
    """Ranking of predictions, highest score first.

    Args:
        scores: (N,) scores.
        keys: (N,) input-order keys (larger = later in the input), used by the stable orders.
        tie_break: See :data:`TieBreak`.

    Returns:
        (N,) indices.
    """
    if tie_break == "reference":
        return np.argsort(scores)[::-1]
    negated = -np.asarray(scores, dtype=np.float64)
    if tie_break == "input_first":
        return np.lexsort((keys, negated))
    return np.lexsort((-keys, negated))


def greedy_match(ok: np.ndarray, scan: np.ndarray, with_gt: bool = False) -> tuple[np.ndarray, ...]:
    """Greedy matching in prediction order, for T thresholds at once.

    Prediction i (in order) takes the first GT ``scan[i, k]`` (in k order) that is still
    unmatched at threshold t and has ``ok[t, i, k]``.

    Args:
        ok: (T, P, G) bool, acceptability of the k-th scanned GT for prediction i.
        scan: (P, G) GT indices in scan order per prediction.
        with_gt: Also return which GT each prediction took.

    Returns:
        ``(tp, gt_matched)``: (T, P) and (T, G) bool; with ``with_gt`` also (T, P) int64, the
        GT index (column of ``ok``'s GT axis as ``scan`` numbers it) or -1.
    """
    count_t, count_p, count_g = ok.shape
    tp = np.zeros((count_t, count_p), dtype=bool)
    matched = np.zeros((count_t, count_g), dtype=bool)
    taken = np.full((count_t, count_p), -1, dtype=np.int64)
    if count_g == 0:
        return (tp, matched, taken) if with_gt else (tp, matched)
    rows = np.arange(count_t)
    for i in range(count_p):
        candidates = ok[:, i, :] & ~matched[:, scan[i]]
        found = candidates.any(axis=1)
        if not found.any():
            continue
        gt = scan[i][candidates.argmax(axis=1)]
        matched[rows[found], gt[found]] = True
        tp[found, i] = True
        taken[found, i] = gt[found]
    return (tp, matched, taken) if with_gt else (tp, matched)


@dataclasses.dataclass
class ClassMatches:
    """One class's matches over all images, in the reference's concatenation order.

    Attributes:
        iou_tp: (T_iou, N) bool TP per IoU threshold, predictions of all images.
        scores: (N,) float64 scores.
        keys: (N,) input-order keys of the predictions (image-major).
        num_gt: GT count of the class.
        pose_tp: (T_pose, M) bool TP per (degree, shift) pair, IoU-0.1-matched predictions.
        pose_scores: (M,) float64 scores.
        pose_keys: (M,) input-order keys.
        pose_num_gt: Number of IoU-0.1-matched GTs.
        gt_keys: (num_gt,) ``image * key_stride + gt_index`` of every GT of the class.
        iou_owner: (T_iou, N) GT key each prediction is charged to: the GT it matched, else
            the same-class GT of its image it overlaps most (IoU > 0), else -1 (none);
            used by the visibility breakdown (:mod:`gce.metrics.visibility`).
        pose_gt_keys: (pose_num_gt,) keys of the IoU-0.1-matched GTs.
        pose_owner: (T_pose, M) the GT each pose candidate matched, else the GT it matched at
            IoU 0.1.
    """

    iou_tp: np.ndarray
    scores: np.ndarray
    keys: np.ndarray
    num_gt: int
    pose_tp: np.ndarray
    pose_scores: np.ndarray
    pose_keys: np.ndarray
    pose_num_gt: int
    gt_keys: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    iou_owner: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 0), np.int64))
    pose_gt_keys: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    pose_owner: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 0), np.int64))


def _charged_gt(iou: np.ndarray) -> np.ndarray:
    """Per prediction row, the GT column of largest IoU when it is > 0 (NaN never), else -1."""
    if iou.shape[1] == 0:
        return np.full(iou.shape[0], -1, dtype=np.int64)
    positive = np.where(iou > 0, iou, -1.0)
    best = np.argmax(positive, axis=1)
    return np.where(positive[np.arange(len(best)), best] > 0, best, -1).astype(np.int64)


def match_blocks(
    blocks: Sequence[Block],
    num_classes: int,
    variant: str,
    iou_thresholds: Sequence[float],
    pose_thresholds: Sequence[tuple[float, float]],
    tie_break: TieBreak = "reference",
    key_stride: int = 1 << 20,
) -> list[ClassMatches]:
    """Greedy IoU and pose matching of every block.

    Args:
        blocks: From :func:`build_blocks`.
        num_classes: Number of non-background classes C.
        variant: IoU variant (a key of ``Block.iou``).
        iou_thresholds: IoU thresholds τ (compared in float32, strict ``>``).
        pose_thresholds: (degrees, cm) pairs (inclusive ``≤``).
        tie_break: Score tie order (see :data:`TieBreak`).
        key_stride: Multiplier making ``image * key_stride + pred_index`` an input-order key.

    Returns:
        One :class:`ClassMatches` per class id 1..C (list index = class id − 1).
    """
    taus = np.array([np.float32(t) for t in iou_thresholds], dtype=np.float32)
    pose_index = [float(t) for t in iou_thresholds].index(IOU_POSE_THRESHOLD)
    degrees = np.array([d for d, _ in pose_thresholds], dtype=np.float64)[:, None, None]
    shifts = np.array([s for _, s in pose_thresholds], dtype=np.float64)[:, None, None]
    parts: list[dict[str, list]] = [defaultdict(list) for _ in range(num_classes)]
    counts = np.zeros((num_classes, 2), dtype=np.int64)
    for block in blocks:
        c = block.class_id - 1
        part = parts[c]
        gt_keys = block.image * key_stride + block.gt_index
        part["gt_keys"].append(gt_keys)
        if block.pred_index.size == 0:  # GTs only: they count as misses
            counts[c, 0] += block.gt_index.size
            continue
        keys = block.image * key_stride + block.pred_index
        order = score_order(block.scores, keys, tie_break)
        scan = block.iou_scan[variant][order]
        ok = block.iou[variant][order[:, None], scan][None] > taus[:, None, None]
        iou_tp, gt_matched, taken = greedy_match(ok, scan, with_gt=True)
        charged = np.where(taken >= 0, taken, _charged_gt(block.iou[variant][order])[None])
        if gt_keys.size == 0:  # predictions only: charged to no GT
            part["iou_owner"].append(np.full(charged.shape, -1, dtype=np.int64))
        else:
            part["iou_owner"].append(np.where(charged >= 0, gt_keys[np.maximum(charged, 0)], -1))
        kept_pred = iou_tp[pose_index]
        kept_gt = gt_matched[pose_index]
        scores = block.scores[order].astype(np.float64)
        part["iou_tp"].append(iou_tp)
        part["scores"].append(scores)
        part["keys"].append(keys[order])
        counts[c] += (block.gt_index.size, int(kept_gt.sum()))
        part["pose_gt_keys"].append(gt_keys[kept_gt])
        if not kept_pred.any():
            continue
        errors = block.errors[order][kept_pred][:, kept_gt]
        pose_scan = np.argsort(np.sum(errors, axis=-1), axis=-1)
        rows = np.arange(pose_scan.shape[0])[:, None]
        rot = errors[rows, pose_scan, 0][None]
        shift = errors[rows, pose_scan, 1][None]
        # the reference skips a pair when `error > threshold`, so a NaN error (a singular sR)
        # passed as a hit; `<=` is the same test for every number and never passes NaN
        pose_ok = (rot <= degrees) & (shift <= shifts)
        pose_tp, _, pose_taken = greedy_match(pose_ok, pose_scan, with_gt=True)
        pose_gts = gt_keys[kept_gt]
        prefilter = gt_keys[taken[pose_index][kept_pred]]  # the IoU-0.1 partner
        part["pose_owner"].append(
            np.where(pose_taken >= 0, pose_gts[np.maximum(pose_taken, 0)], prefilter[None])
        )
        part["pose_tp"].append(pose_tp)
        part["pose_scores"].append(scores[kept_pred])
        part["pose_keys"].append(keys[order][kept_pred])
    out = []
    for c in range(num_classes):
        part = parts[c]

        def cat(name: str, rows: int | None, part: dict = part, dtype: type = bool) -> np.ndarray:
            if not part[name]:
                return np.zeros((rows, 0), dtype=dtype) if rows is not None else np.zeros(0)
            return np.concatenate(part[name], axis=-1)

        out.append(
            ClassMatches(
                iou_tp=cat("iou_tp", len(taus)),
                scores=cat("scores", None),
                keys=cat("keys", None).astype(np.int64),
                num_gt=int(counts[c, 0]),
                pose_tp=cat("pose_tp", len(pose_thresholds)),
                pose_scores=cat("pose_scores", None),
                pose_keys=cat("pose_keys", None).astype(np.int64),
                pose_num_gt=int(counts[c, 1]),
                gt_keys=cat("gt_keys", None).astype(np.int64),
                iou_owner=cat("iou_owner", len(taus), dtype=np.int64),
                pose_gt_keys=cat("pose_gt_keys", None).astype(np.int64),
                pose_owner=cat("pose_owner", len(pose_thresholds), dtype=np.int64),
            )
        )
    return out
