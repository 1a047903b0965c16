"""Deterministic synthetic result sets for examples, tests and the evaluation benchmark.

Generates per-image result dicts in the standard format (docs/reference-behaviour.md#result-files):
GT boxes ``[s·R | t]`` with unit-norm extents, and predictions that are noisy copies of the
GTs (so they match at various IoU / pose thresholds) plus the cases an evaluator must handle:
duplicates, wrong-class predictions, background false positives, missed GTs, images with no GT
or no prediction, mugs with handle visibility 0 and 1, and optionally tied scores.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from gce.metrics.protocols import Protocol, get_protocol


def _pose(rng: np.random.Generator, scale: float, rotation: np.ndarray, t: np.ndarray):
    RT = np.eye(4)
    RT[:3, :3] = scale * rotation
    RT[:3, 3] = t
    return RT


def _perturb(rng: np.random.Generator, RT: np.ndarray, size: np.ndarray, level: float):
    scale = np.cbrt(np.linalg.det(RT[:3, :3]))
    rotation = RT[:3, :3] / scale
    noise = Rotation.from_rotvec(rng.normal(0, np.deg2rad(6 * level), 3)).as_matrix()
    new_scale = scale * np.exp(rng.normal(0, 0.08 * level))
    t = RT[:3, 3] + rng.normal(0, 0.02 * level, 3)
    new_size = size * np.exp(rng.normal(0, 0.08 * level, 3))
    new_size = new_size / np.linalg.norm(new_size)
    return _pose(rng, new_scale, rotation @ noise, t), new_size


def make_image(
    rng: np.random.Generator,
    protocol: Protocol,
    max_objects: int = 6,
    tied_scores: bool = False,
    dtype: type = np.float32,
) -> dict[str, Any]:
    """One synthetic image's result dict.

    Args:
        rng: Random generator.
        protocol: Protocol whose class ids are used.
        max_objects: Upper bound on GT objects.
        tied_scores: Score every prediction 1.0 (HouseCat6D oracle-detection style).
        dtype: Float dtype of the arrays (result writers use float32 or float64).

    Returns:
        A standard result dict.
    """
    num_classes = len(protocol.classes)
    num_gt = int(rng.integers(0, max_objects + 1)) if rng.random() > 0.05 else 0
    gt_ids, gt_RTs, gt_sizes = [], [], []
    for _ in range(num_gt):
        gt_ids.append(int(rng.integers(1, num_classes + 1)))
        size = rng.uniform(0.3, 1.0, 3)
        gt_sizes.append(size / np.linalg.norm(size))
        t = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(0.5, 1.2)])
        rotation = Rotation.random(random_state=rng).as_matrix()
        gt_RTs.append(_pose(rng, rng.uniform(0.08, 0.3), rotation, t))
    handle = rng.integers(0, 2, num_gt)
    pred_ids, pred_RTs, pred_sizes = [], [], []
    no_predictions = rng.random() < 0.05
    for k in range(num_gt if not no_predictions else 0):
        if rng.random() < 0.1:
            continue  # a missed GT
        copies = 2 if rng.random() < 0.1 else 1  # duplicates
        for _ in range(copies):
            RT, size = _perturb(rng, gt_RTs[k], gt_sizes[k], rng.uniform(0.1, 2.0))
            wrong = rng.random() < 0.08
            pred_ids.append(int(rng.integers(1, num_classes + 1)) if wrong else gt_ids[k])
            pred_RTs.append(RT)
            pred_sizes.append(size)
    for _ in range(0 if no_predictions else int(rng.poisson(0.5))):  # background FPs
        size = rng.uniform(0.3, 1.0, 3)
        t = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.3, 0.3), rng.uniform(0.4, 1.5)])
        rotation = Rotation.random(random_state=rng).as_matrix()
        pred_ids.append(int(rng.integers(1, num_classes + 1)))
        pred_RTs.append(_pose(rng, rng.uniform(0.08, 0.3), rotation, t))
        pred_sizes.append(size / np.linalg.norm(size))
    num_pred = len(pred_ids)
    if tied_scores:
        scores = np.ones(num_pred)
    else:
        scores = rng.random(num_pred)
        if rng.random() < 0.2 and num_pred:  # occasional partial ties
            scores = np.round(scores, 1)
    boxes = rng.integers(1, 400, (num_gt, 4))
    return {
        "gt_class_ids": np.array(gt_ids, dtype=np.int32),
        "gt_bboxes": boxes.astype(np.int32),
        "gt_RTs": np.array(gt_RTs, dtype=dtype).reshape(num_gt, 4, 4),
        "gt_scales": np.array(gt_sizes, dtype=dtype).reshape(num_gt, 3),
        "gt_handle_visibility": handle.astype(np.int64),
        "pred_class_ids": np.array(pred_ids, dtype=np.int64),
        "pred_bboxes": rng.integers(1, 400, (num_pred, 4)).astype(np.int32),
        "pred_RTs": np.array(pred_RTs, dtype=dtype).reshape(num_pred, 4, 4),
        "pred_scales": np.array(pred_sizes, dtype=dtype).reshape(num_pred, 3),
        "pred_scores": scores.astype(dtype),
    }


def make_results(
    seed: int,
    protocol: str | Protocol,
    num_images: int,
    max_objects: int = 6,
    tied_scores: bool = False,
    dtype: type = np.float32,
) -> list[dict[str, Any]]:
    """A deterministic synthetic result set.

    Args:
        seed: Seed of ``numpy.random.default_rng``.
        protocol: Protocol name or object.
        num_images: Number of images.
        max_objects: Upper bound on GT objects per image.
        tied_scores: Score every prediction 1.0.
        dtype: Float dtype of the arrays.

    Returns:
        ``num_images`` result dicts.
    """
    protocol = get_protocol(protocol)
    rng = np.random.default_rng(seed)
    return [make_image(rng, protocol, max_objects, tied_scores, dtype) for _ in range(num_images)]
