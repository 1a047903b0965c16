import math

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch.utils.data import default_collate

from gce.data.augment import (
    AugmentConfig,
    BatchAugmenter,
    pose_to_augmented,
    pose_to_camera,
    transform_points,
)
from gce.data.datasets import PoseDataset
from gce.data.housecat6d import HouseCat6D
from gce.data.sample import SampleConfig


def _batch(housecat, n=4):
    root, _ = housecat
    config = SampleConfig(image_size=56, num_points=256, fill_depth=False, point_jitter=False)
    dataset = PoseDataset(HouseCat6D(root), "train", config, train=True)
    return default_collate([dataset[(0, i)] for i in range(n)])


def test_augmented_points_stay_on_the_transformed_model(housecat):
    batch = _batch(housecat)
    posed = (
        batch["model_points"] @ batch["rotation"].transpose(1, 2) + batch["translation"][:, None]
    )
    batch = BatchAugmenter(AugmentConfig(photometric=False), seed=1)(batch)
    assert not torch.allclose(batch["points"], batch["points_camera"])
    moved = transform_points(
        posed, batch["aug_rotation"], batch["aug_scale"], batch["aug_translation"]
    )
    # the GT mapped into the augmented frame poses the model onto the augmented points
    r, t, s = pose_to_augmented(batch["rotation"], batch["translation"], batch["size"], batch)
    via_pose = (
        batch["aug_scale"][:, None, None] * batch["model_points"] @ r.transpose(1, 2) + t[:, None]
    )
    for b in range(len(moved)):
        pts = batch["points"][b].numpy()
        dist = cKDTree(moved[b].numpy()).query(pts)[0]
        assert np.median(dist) < 4e-3 * 1.25  # the unaugmented tolerance, scaled by Δs ≤ 1.25
        np.testing.assert_allclose(via_pose[b].numpy(), moved[b].numpy(), atol=1e-5)
        np.testing.assert_allclose(
            s[b].numpy(), batch["size"][b].numpy() * batch["aug_scale"][b].item(), rtol=1e-6
        )


def test_transform_matches_agpose_formula_and_ranges(housecat):
    batch = _batch(housecat)
    camera = batch["points"].clone()
    center = camera.mean(1)
    batch = BatchAugmenter(AugmentConfig(photometric=False), seed=2)(batch)
    delta_r = batch["aug_rotation"].transpose(1, 2)
    delta_s = 1.0 / batch["aug_scale"]
    assert ((delta_s >= 0.8) & (delta_s <= 1.2)).all()
    assert torch.allclose(batch["center"], center)
    # recover Δt from t_A and check AG-Pose's centred form p_aug - c = Δrᵀ(p - c - Δt)/Δs
    ta = batch["aug_translation"]
    delta_t = ((center - ta)[:, None] @ delta_r.transpose(1, 2))[:, 0] * delta_s[:, None] - center
    assert (delta_t.abs() <= 0.02 + 1e-5).all()
    agpose = ((camera - center[:, None] - delta_t[:, None]) / delta_s[:, None, None]) @ delta_r
    assert torch.allclose(batch["points"] - center[:, None], agpose, atol=1e-5)
    angles = torch.rad2deg(
        torch.arccos(((torch.diagonal(delta_r, dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1))
    )
    assert (angles <= math.sqrt(3) * 20 + 1e-3).all()


def test_predictions_map_back_to_the_camera_frame(housecat):
    batch = BatchAugmenter(AugmentConfig(photometric=False), seed=3)(_batch(housecat))
    r, t, s = pose_to_augmented(batch["rotation"], batch["translation"], batch["size"], batch)
    r2, t2, s2 = pose_to_camera(r, t, s, batch)
    assert torch.allclose(r2, batch["rotation"], atol=1e-5)
    assert torch.allclose(t2, batch["translation"], atol=1e-6)
    assert torch.allclose(s2, batch["size"], atol=1e-6)


def test_off_is_the_identity_and_photometric_only_touches_rgb(housecat):
    batch = _batch(housecat, 2)
    rgb, points = batch["rgb"].clone(), batch["points"].clone()
    out = BatchAugmenter(AugmentConfig.off())(dict(batch))
    assert torch.equal(out["points"], points) and torch.equal(out["rgb"], rgb)
    assert torch.equal(out["aug_rotation"], torch.eye(3).expand(2, 3, 3))
    out = BatchAugmenter(AugmentConfig(geometric=False), seed=0)(dict(batch))
    assert torch.equal(out["points"], points) and not torch.allclose(out["rgb"], rgb)
    assert out["rgb"].shape == rgb.shape and torch.isfinite(out["rgb"]).all()


def test_augmentation_is_seeded_by_the_batch(housecat):
    a = BatchAugmenter(AugmentConfig(), seed=7)(_batch(housecat, 2))
    b = BatchAugmenter(AugmentConfig(), seed=7)(_batch(housecat, 2))
    c = BatchAugmenter(AugmentConfig(photometric=False), seed=8)(_batch(housecat, 2))
    assert torch.equal(a["points"], b["points"]) and torch.equal(a["rgb"], b["rgb"])
    assert not torch.equal(a["points"], c["points"])


def _split(batch: dict, rows: list[int]) -> dict:
    return {
        k: v[rows] if isinstance(v, torch.Tensor) else [v[i] for i in rows]
        for k, v in batch.items()
    }


def test_augmentation_is_seeded_per_sample_not_per_batch(housecat):
    # A sample draws the same augmentation in a batch of 4 as in either half, in any order:
    # DDP shards of B/2 then augment as one process at B.
    full = _batch(housecat, 4)
    assert full["index"].tolist() == [0, 1, 2, 3]
    augmenter = BatchAugmenter(AugmentConfig(), seed=5)
    whole = augmenter({k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in full.items()})
    for rows in ([0, 1], [3, 2]):
        part = augmenter(_split(full, rows))
        for key in ("points", "aug_rotation", "aug_scale", "aug_translation"):
            torch.testing.assert_close(part[key], whole[key][rows], rtol=0, atol=1e-6)
        torch.testing.assert_close(part["rgb"], whole["rgb"][rows], rtol=0, atol=1e-5)
    assert not torch.allclose(whole["aug_rotation"][0], whole["aug_rotation"][1])
    assert not torch.allclose(whole["rgb"][0] - full["rgb"][0], whole["rgb"][1] - full["rgb"][1])


def test_augmentation_seed_depends_on_seed_epoch_and_index(housecat):
    augmenter = BatchAugmenter(AugmentConfig(photometric=False), seed=5)
    base = augmenter(_batch(housecat, 2))
    later = _batch(housecat, 2)
    later["epoch"] = later["epoch"] + 1 if "epoch" in later else torch.ones(2, dtype=torch.long)
    moved = _batch(housecat, 2)
    moved["index"] = moved["index"] + 10
    other_seed = BatchAugmenter(AugmentConfig(photometric=False), seed=6)(_batch(housecat, 2))
    for other in (augmenter(later), augmenter(moved), other_seed):
        assert not torch.allclose(other["aug_rotation"], base["aug_rotation"])
    assert augmenter.sample_seeds(_batch(housecat, 2)) == augmenter.sample_seeds(
        _batch(housecat, 2)
    )


def test_geometric_probability_leaves_some_samples_untouched(housecat):
    batch = _batch(housecat)
    cfg = AugmentConfig(photometric=False, geometric_p=0.0)
    out = BatchAugmenter(cfg)(batch)
    assert torch.allclose(out["points"], out["points_camera"], atol=1e-6)
