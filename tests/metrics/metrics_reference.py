"""A deliberately simple second implementation of the protocol, with plain loops.

Transcribed step by step from the reference (NOCS_CVPR2019 utils.py / DPDN / AG-Pose
``compute_independent_mAP``; docs/reference-behaviour.md#protocol-steps), one pair at a time,
so that the vectorised gce implementation can be cross-checked against it.
"""

from __future__ import annotations

import math

import numpy as np


def get_3d_bbox(scale):
    bbox_3d = (
        np.array(
            [
                [scale[0] / 2, +scale[1] / 2, scale[2] / 2],
                [scale[0] / 2, +scale[1] / 2, -scale[2] / 2],
                [-scale[0] / 2, +scale[1] / 2, scale[2] / 2],
                [-scale[0] / 2, +scale[1] / 2, -scale[2] / 2],
                [+scale[0] / 2, -scale[1] / 2, scale[2] / 2],
                [+scale[0] / 2, -scale[1] / 2, -scale[2] / 2],
                [-scale[0] / 2, -scale[1] / 2, scale[2] / 2],
                [-scale[0] / 2, -scale[1] / 2, -scale[2] / 2],
            ]
        )
        + 0
    )
    return bbox_3d.transpose()


def transform_coordinates_3d(coordinates, RT):
    coordinates = np.vstack([coordinates, np.ones((1, coordinates.shape[1]), dtype=np.float32)])
    new_coordinates = RT @ coordinates
    return new_coordinates[:3, :] / new_coordinates[3, :]


def asymmetric_3d_iou(RT_1, RT_2, scales_1, scales_2, axis):
    bbox_3d_1 = transform_coordinates_3d(get_3d_bbox(scales_1), RT_1)
    bbox_3d_2 = transform_coordinates_3d(get_3d_bbox(scales_2), RT_2)
    bbox_1_max = np.amax(bbox_3d_1, axis=axis)
    bbox_1_min = np.amin(bbox_3d_1, axis=axis)
    bbox_2_max = np.amax(bbox_3d_2, axis=axis)
    bbox_2_min = np.amin(bbox_3d_2, axis=axis)
    overlap_min = np.maximum(bbox_1_min, bbox_2_min)
    overlap_max = np.minimum(bbox_1_max, bbox_2_max)
    if np.amin(overlap_max - overlap_min) < 0:
        intersections = 0
    else:
        intersections = np.prod(overlap_max - overlap_min)
    union = np.prod(bbox_1_max - bbox_1_min) + np.prod(bbox_2_max - bbox_2_min) - intersections
    return intersections / union


def y_rotation_matrix(theta):
    return np.array(
        [
            [np.cos(theta), 0, np.sin(theta), 0],
            [0, 1, 0, 0],
            [-np.sin(theta), 0, np.cos(theta), 0],
            [0, 0, 0, 1],
        ]
    )


def compute_3d_iou_new(RT_1, RT_2, scales_1, scales_2, symmetric, axis):
    if symmetric:
        n = 20
        max_iou = 0
        for i in range(n):
            rotated_RT_1 = RT_1 @ y_rotation_matrix(2 * math.pi * i / float(n))
            max_iou = max(max_iou, asymmetric_3d_iou(rotated_RT_1, RT_2, scales_1, scales_2, axis))
        return max_iou
    return asymmetric_3d_iou(RT_1, RT_2, scales_1, scales_2, axis)


def compute_3d_matches(gt_RTs, gt_scales, gt_sym, pred_RTs, pred_scales, pred_scores, taus, axis):
    num_pred = len(pred_scores)
    num_gt = len(gt_RTs)
    indices = np.zeros(0, dtype=int)
    if num_pred:
        indices = np.argsort(pred_scores)[::-1]
        pred_scores = pred_scores[indices].copy()
        pred_scales = pred_scales[indices].copy()
        pred_RTs = pred_RTs[indices].copy()
    overlaps = np.zeros((num_pred, num_gt), dtype=np.float32)
    for i in range(num_pred):
        for j in range(num_gt):
            overlaps[i, j] = compute_3d_iou_new(
                pred_RTs[i], gt_RTs[j], pred_scales[i, :], gt_scales[j], gt_sym[j], axis
            )
    pred_matches = -1 * np.ones([len(taus), num_pred])
    gt_matches = -1 * np.ones([len(taus), num_gt])
    for s, iou_thres in enumerate(taus):
        for i in range(num_pred):
            sorted_ixs = np.argsort(overlaps[i])[::-1]
            for j in sorted_ixs:
                if gt_matches[s, j] > -1:
                    continue
                iou = overlaps[i, j]
                if iou < iou_thres:
                    break
                if iou > iou_thres:
                    gt_matches[s, j] = i
                    pred_matches[s, i] = j
                    break
    return gt_matches, pred_matches, overlaps, indices


def compute_rt_error(RT_1, RT_2, symmetric):
    R1 = RT_1[:3, :3] / np.cbrt(np.linalg.det(RT_1[:3, :3]))
    T1 = RT_1[:3, 3]
    R2 = RT_2[:3, :3] / np.cbrt(np.linalg.det(RT_2[:3, :3]))
    T2 = RT_2[:3, 3]
    if symmetric:
        y = np.array([0, 1, 0])
        y1 = R1 @ y
        y2 = R2 @ y
        theta = np.arccos(y1.dot(y2) / (np.linalg.norm(y1) * np.linalg.norm(y2)))
    else:
        R = R1 @ R2.transpose()
        theta = np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))
    theta *= 180 / np.pi
    shift = np.linalg.norm(T1 - T2) * 100
    return np.array([theta, shift])


def compute_rt_matches(overlaps, degree_list, shift_list):
    num_pred, num_gt = overlaps.shape[:2]
    pred_matches = -1 * np.ones((len(degree_list), len(shift_list), num_pred))
    gt_matches = -1 * np.ones((len(degree_list), len(shift_list), num_gt))
    if num_pred == 0 or num_gt == 0:
        return gt_matches, pred_matches
    for d, degree_thres in enumerate(degree_list):
        for s, shift_thres in enumerate(shift_list):
            for i in range(num_pred):
                sum_degree_shift = np.sum(overlaps[i, :, :], axis=-1)
                sorted_ixs = np.argsort(sum_degree_shift)
                for j in sorted_ixs:
                    if gt_matches[d, s, j] > -1:
                        continue
                    if overlaps[i, j, 0] > degree_thres or overlaps[i, j, 1] > shift_thres:
                        continue
                    gt_matches[d, s, j] = i
                    pred_matches[d, s, i] = j
                    break
    return gt_matches, pred_matches


def compute_ap_from_matches_scores(pred_match, pred_scores, gt_match):
    score_indices = np.argsort(pred_scores)[::-1]
    pred_match = pred_match[score_indices]
    with np.errstate(invalid="ignore", divide="ignore"):
        precisions = np.cumsum(pred_match > -1) / (np.arange(len(pred_match)) + 1)
        recalls = np.cumsum(pred_match > -1).astype(np.float32) / len(gt_match)
    precisions = np.concatenate([[0], precisions, [0]])
    recalls = np.concatenate([[0], recalls, [1]])
    for i in range(len(precisions) - 2, -1, -1):
        precisions[i] = np.maximum(precisions[i], precisions[i + 1])
    indices = np.where(recalls[:-1] != recalls[1:])[0] + 1
    return np.sum((recalls[indices] - recalls[indices - 1]) * precisions[indices])


def reference_map(
    results,
    synset_names,
    symmetric,
    handle_class,
    degrees,
    shifts,
    taus,
    axis=0,
    pose_tau=0.1,
):
    """compute_independent_mAP with use_matches_for_pose=True; returns (iou_aps, pose_aps).

    ``symmetric`` names the classes searched over y rotations / given the y-axis error;
    ``handle_class`` (or None) is the class whose handle_visibility 0 makes a GT symmetric.
    Shapes as the reference: (C+1, n_iou) and (C+1, n_deg+1, n_shift+1), row 0 = BG.
    """
    num_classes = len(synset_names)
    degree_list = [*list(degrees), 360]
    shift_list = [*list(shifts), 100]
    taus = list(taus)
    thres_ind = taus.index(pose_tau)
    iou_aps = np.zeros((num_classes + 1, len(taus)))
    iou_pred = [np.zeros((len(taus), 0)) for _ in range(num_classes)]
    iou_scores = [np.zeros((len(taus), 0)) for _ in range(num_classes)]
    iou_gt = [np.zeros((len(taus), 0)) for _ in range(num_classes)]
    pose_aps = np.zeros((num_classes + 1, len(degree_list), len(shift_list)))
    shape = (len(degree_list), len(shift_list), 0)
    pose_pred = [np.zeros(shape) for _ in range(num_classes)]
    pose_gt = [np.zeros(shape) for _ in range(num_classes)]
    pose_scores = [np.zeros(shape) for _ in range(num_classes)]
    for result in results:
        gt_class_ids = result["gt_class_ids"].astype(np.int32)
        gt_RTs = np.array(result["gt_RTs"])
        gt_scales = np.array(result["gt_scales"])
        gt_hv = result.get("gt_handle_visibility")
        if gt_hv is None:
            gt_hv = np.ones(len(gt_class_ids))
        pred_class_ids = result["pred_class_ids"]
        pred_scales = result["pred_scales"]
        pred_scores = result["pred_scores"]
        pred_RTs = np.array(result["pred_RTs"])
        if len(gt_class_ids) == 0 and len(pred_class_ids) == 0:
            continue
        for cls_id in range(1, num_classes):
            gmask = gt_class_ids == cls_id
            pmask = pred_class_ids == cls_id
            c_gt_RTs = gt_RTs[gmask] if len(gt_class_ids) else np.zeros((0, 4, 4))
            c_gt_scales = gt_scales[gmask] if len(gt_class_ids) else np.zeros((0, 3))
            c_pred_RTs = pred_RTs[pmask] if len(pred_class_ids) else np.zeros((0, 4, 4))
            c_pred_scales = pred_scales[pmask] if len(pred_class_ids) else np.zeros((0, 3))
            c_pred_scores = pred_scores[pmask] if len(pred_class_ids) else np.zeros(0)
            name = synset_names[cls_id]
            c_hv = gt_hv[gmask] if (name == handle_class and len(gt_class_ids)) else None
            n_g = len(c_gt_RTs)
            c_sym = [name in symmetric or (c_hv is not None and c_hv[j] == 0) for j in range(n_g)]
            gm, pm, _, idx = compute_3d_matches(
                c_gt_RTs, c_gt_scales, c_sym, c_pred_RTs, c_pred_scales, c_pred_scores, taus, axis
            )
            if len(idx):
                c_pred_RTs = c_pred_RTs[idx]
                c_pred_scores = c_pred_scores[idx]
            iou_pred[cls_id] = np.concatenate((iou_pred[cls_id], pm), axis=-1)
            tile = np.tile(c_pred_scores, (len(taus), 1))
            iou_scores[cls_id] = np.concatenate((iou_scores[cls_id], tile), axis=-1)
            iou_gt[cls_id] = np.concatenate((iou_gt[cls_id], gm), axis=-1)
            keep_p = pm[thres_ind, :] > -1
            keep_g = gm[thres_ind, :] > -1
            k_pred_RTs = c_pred_RTs[keep_p] if len(keep_p) else np.zeros((0, 4, 4))
            k_scores = c_pred_scores[keep_p] if len(keep_p) else np.zeros(0)
            k_gt_RTs = c_gt_RTs[keep_g] if len(keep_g) else np.zeros((0, 4, 4))
            k_sym = [c_sym[j] for j in range(n_g) if keep_g[j]]
            overlaps = np.zeros((len(k_pred_RTs), len(k_gt_RTs), 2))
            for i in range(len(k_pred_RTs)):
                for j in range(len(k_gt_RTs)):
                    overlaps[i, j, :] = compute_rt_error(k_pred_RTs[i], k_gt_RTs[j], k_sym[j])
            pgm, ppm = compute_rt_matches(overlaps, degree_list, shift_list)
            pose_pred[cls_id] = np.concatenate((pose_pred[cls_id], ppm), axis=-1)
            tile = np.tile(k_scores, (len(degree_list), len(shift_list), 1))
            pose_scores[cls_id] = np.concatenate((pose_scores[cls_id], tile), axis=-1)
            pose_gt[cls_id] = np.concatenate((pose_gt[cls_id], pgm), axis=-1)
    for cls_id in range(1, num_classes):
        for s in range(len(taus)):
            iou_aps[cls_id, s] = compute_ap_from_matches_scores(
                iou_pred[cls_id][s, :], iou_scores[cls_id][s, :], iou_gt[cls_id][s, :]
            )
    iou_aps[-1, :] = np.mean(iou_aps[1:-1, :], axis=0)
    for i in range(len(degree_list)):
        for j in range(len(shift_list)):
            for cls_id in range(1, num_classes):
                pose_aps[cls_id, i, j] = compute_ap_from_matches_scores(
                    pose_pred[cls_id][i, j, :],
                    pose_scores[cls_id][i, j, :],
                    pose_gt[cls_id][i, j, :],
                )
            pose_aps[-1, i, j] = np.mean(pose_aps[1:-1, i, j])
    return iou_aps, pose_aps
