"""All-points (VOC) average precision as the NOCS protocol computes it.

Mirrors NOCS ``compute_ap_from_matches_scores`` (docs/reference-behaviour.md#ap-and-float32-recall)
operation by operation: float64 precision, recall cast to **float32** before the
division by the GT count, padding, right-to-left precision envelope, and ``np.sum`` (pairwise)
over the recall steps. TP, FP, TP over 3 GTs therefore gives 0.5555555721124013, not 5/9.
"""

from __future__ import annotations

import numpy as np


def reference_score_order(scores: np.ndarray) -> np.ndarray:
    """The reference's ranking: numpy's default (unstable) ``argsort`` reversed.

    Args:
        scores: (N,) scores.

    Returns:
        (N,) indices, highest score first; ties in whatever order numpy's quicksort leaves.
    """
    return np.argsort(scores)[::-1]


def average_precision(
    tp: np.ndarray, scores: np.ndarray, num_gt: int, order: np.ndarray | None = None
) -> np.ndarray:
    """AP for several thresholds that share one prediction list.

    Args:
        tp: (T, N) bool, whether prediction n is a true positive at threshold t.
        scores: (N,) float64 scores (the reference concatenates them as float64).
        num_gt: Number of GT instances (the recall denominator).
        order: Ranking of the N predictions; default :func:`reference_score_order`.

    Returns:
        (T,) float64 APs: 0 when there is neither a GT nor a prediction, NaN when there are
        predictions but no GT.
    """
    tp = np.asarray(tp, dtype=bool)
    if order is None:
        order = reference_score_order(scores)
    count = tp.shape[1]
    hits = np.cumsum(tp[:, order], axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        precisions = hits / (np.arange(count) + 1)
        recalls = hits.astype(np.float32) / num_gt
    rows = tp.shape[0]
    precisions = np.concatenate([np.zeros((rows, 1)), precisions, np.zeros((rows, 1))], axis=1)
    recalls = np.concatenate(
        [np.zeros((rows, 1)), recalls.astype(np.float64), np.ones((rows, 1))], axis=1
    )
    precisions = np.maximum.accumulate(precisions[:, ::-1], axis=1)[:, ::-1]
    aps = np.empty(rows)
    for t in range(rows):
        recall, precision = recalls[t], precisions[t]
        steps = np.where(recall[:-1] != recall[1:])[0] + 1
        aps[t] = np.sum((recall[steps] - recall[steps - 1]) * precision[steps])
    return aps
