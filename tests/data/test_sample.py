"""The sample builder on the HouseCat6D fixture.

Tolerances: with exact (unfilled) depth, back-projected points lie within 3 mm of the posed
model (max; median under 1 mm: mm depth rounding plus the 10k-sample reference spacing). With
IP-Basic filling on, the dilation moves depths by up to 3 pixels' slope and blurs edges on
these 20-pixel objects, so the median stays under 5 mm.
"""

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from gce.data.datasets import PoseDataset
from gce.data.housecat6d import HouseCat6D
from gce.data.sample import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    SampleConfig,
    build_sample,
    get_bbox,
    load_frame,
)
from gce.errors import DataError
from gce.geometry.camera import project


def _surface_distance(reader, sample):
    r, t = sample["rotation"].numpy(), sample["translation"].numpy()
    dense = reader.dense_cloud(sample["model_id"]) @ r.T + t
    return cKDTree(dense).query(sample["points"].numpy())[0]


@pytest.mark.parametrize(
    ("bbox", "height", "width", "expected"),
    [
        ((100, 200, 150, 260), 852, 1096, (85, 165, 190, 270)),  # 60 px -> side 80
        ((0, 0, 40, 40), 852, 1096, (0, 80, 0, 80)),  # 40 px -> 80, shifted into the image
        ((300, 300, 900, 900), 852, 1096, (380, 820, 380, 820)),  # capped at 440
        ((840, 1090, 852, 1096), 852, 1096, (812, 852, 1056, 1096)),  # bottom-right corner
        ((10, 10, 110, 150), 120, 160, (0, 120, 20, 140)),  # side capped by a small image
    ],
)
def test_crop_rule(bbox, height, width, expected):
    rmin, rmax, cmin, cmax = get_bbox(bbox, height, width)
    assert (rmin, rmax, cmin, cmax) == expected
    assert rmax - rmin == cmax - cmin
    assert rmin >= 0 and rmax <= height and cmin >= 0 and cmax <= width


def test_points_lie_on_the_posed_model_with_exact_depth(housecat):
    root, _ = housecat
    reader = HouseCat6D(root)
    dataset = PoseDataset(reader, "test", SampleConfig(fill_depth=False), train=False)
    assert len(dataset) == 4
    for i in range(len(dataset)):
        sample = dataset[i]
        distance = _surface_distance(reader, sample)
        assert np.median(distance) < 1e-3 and distance.max() < 3e-3, sample["model_id"]


def test_points_lie_on_the_posed_model_with_filled_depth(housecat):
    root, _ = housecat
    reader = HouseCat6D(root)
    dataset = PoseDataset(reader, "train", SampleConfig(point_jitter=False), train=True)
    for i in range(len(dataset)):
        sample = dataset[(0, i)]
        assert np.median(_surface_distance(reader, sample)) < 5e-3, sample["image_key"]


def test_model_points_are_metric_and_posed_onto_the_observation(housecat):
    root, _ = housecat
    reader = HouseCat6D(root)
    sample = PoseDataset(reader, "test", SampleConfig(fill_depth=False), train=False)[0]
    posed = (
        sample["model_points"].numpy() @ sample["rotation"].numpy().T
        + sample["translation"].numpy()
    )
    distance = cKDTree(posed).query(sample["points"].numpy())[0]
    assert np.median(distance) < 3e-3  # 1024 FPS points on a 6-7 cm box


def test_choose_indexes_the_pixel_each_point_came_from(housecat):
    root, _ = housecat
    reader = HouseCat6D(root)
    dataset = PoseDataset(reader, "test", SampleConfig(fill_depth=False), train=False)
    for i in range(len(dataset)):
        sample = dataset[i]
        rmin, _, cmin, cmax = sample["crop"].tolist()
        fx, fy, cx, cy = sample["intrinsics"].tolist()
        intrinsics = type(reader.frames("test")[0].intrinsics)(fx, fy, cx, cy)
        uv = np.round(project(sample["points"].numpy().astype(np.float64), intrinsics))
        rows, cols = uv[:, 1] - rmin, uv[:, 0] - cmin
        ratio = 224 / (cmax - cmin)
        expected = np.floor(rows * ratio) * 224 + np.floor(cols * ratio)
        np.testing.assert_array_equal(sample["choose"].numpy(), expected.astype(np.int64))


def test_rgb_crop_shows_the_object_at_the_chosen_pixels(housecat):
    root, _ = housecat
    reader = HouseCat6D(root)
    sample = PoseDataset(reader, "test", SampleConfig(fill_depth=False), train=False)[0]
    assert sample["model_id"] == "box-b"  # instance 1: rendered red in the fixture
    assert sample["rgb"].shape == (3, 224, 224) and sample["rgb"].dtype == torch.float32
    rgb = sample["rgb"].numpy().transpose(1, 2, 0) * IMAGENET_STD + IMAGENET_MEAN
    pixels = rgb.reshape(-1, 3)[sample["choose"].numpy()]
    red = (pixels[:, 0] > pixels[:, 1]) & (pixels[:, 0] > pixels[:, 2])
    assert red.mean() > 0.9


def test_parts_crop_is_nearest_neighbour_integer_ids(housecat):
    root, _ = housecat
    sample = PoseDataset(HouseCat6D(root), "test", SampleConfig(), train=False)[0]
    parts = sample["parts"]
    assert parts.shape == (1, 224, 224) and parts.dtype == torch.int64
    assert set(parts.unique().tolist()) <= {0, 10, 11, 20, 21, 30, 31}
    at_points = parts.reshape(-1)[sample["choose"]]
    assert (at_points // 10 == 1).float().mean() > 0.9  # instance 1's parts
    no_parts = PoseDataset(HouseCat6D(root, extra_channels=()), "test", SampleConfig(), train=False)
    assert "parts" not in no_parts[0]


def test_too_small_test_instances_are_filtered_but_kept_in_gt(housecat):
    root, _ = housecat
    dataset = PoseDataset(HouseCat6D(root), "test", SampleConfig(), train=False)
    assert {dataset[i]["model_id"] for i in range(len(dataset))} == {"box-b", "bottle-b"}
    gt = dataset.frame_ground_truth("test_scene1/000000")
    assert [g.model_id for g in gt] == ["box-b", "bottle-b", "can-tiny"]


def test_few_pixels_are_sampled_with_replacement_and_none_is_an_error(housecat):
    root, _ = housecat
    reader = HouseCat6D(root)
    record = reader.load_labels(reader.frames("test")[0])
    config = SampleConfig()
    frame = load_frame(record, config)
    tiny = record.gt[2]
    rng = np.random.default_rng(0)
    try:
        sample = build_sample(frame, tiny, rng, config, train=False)
    except DataError as error:
        assert "no pixel with valid depth" in str(error)
    else:
        assert sample["points"].shape == (1024, 3)
        assert len(np.unique(sample["choose"].numpy())) < 1024


def test_symmetric_classes_get_the_max_trace_rotation(housecat):
    root, written = housecat
    reader = HouseCat6D(root)
    dataset = PoseDataset(reader, "test", SampleConfig(), train=False)
    bottle = next(dataset[i] for i in range(len(dataset)) if dataset[i]["model_id"] == "bottle-b")
    gt = written[bottle["image_key"]]["rotations"][1].astype(np.float64)
    label = bottle["rotation"].numpy().astype(np.float64)
    assert bottle["symmetric"].item() is True
    delta = gt.T @ label
    np.testing.assert_allclose(delta[1], [0, 1, 0], atol=1e-5)  # same orbit about y
    assert np.trace(label) >= np.trace(gt) - 1e-6
    box = dataset[0]
    np.testing.assert_array_equal(
        box["rotation"].numpy(), written[box["image_key"]]["rotations"][0]
    )


def test_draws_are_seeded_by_seed_epoch_and_index(housecat):
    root, _ = housecat
    dataset = PoseDataset(HouseCat6D(root), "train", SampleConfig(), train=True, seed=5)
    a, b, c = dataset[(2, 3)], dataset[(2, 3)], dataset[(3, 3)]
    assert torch.equal(a["points"], b["points"]) and a["model_id"] == b["model_id"]
    assert not torch.equal(a["points"], c["points"])
    assert a["epoch"].item() == 2 and a["index"].item() == 3


def test_training_jitter_is_clipped_to_5_mm(housecat):
    root, _ = housecat
    reader = HouseCat6D(root)
    clean = PoseDataset(reader, "train", SampleConfig(point_jitter=False), train=True)[(0, 0)]
    noisy = PoseDataset(reader, "train", SampleConfig(point_jitter=True), train=True)[(0, 0)]
    difference = (noisy["points"] - clean["points"]).abs()
    assert 0 < difference.max() <= 0.005 + 1e-6


def test_object_aware_mask_keeps_points_on_the_model_and_drops_outliers(housecat):
    from torch.utils.data import default_collate

    from gce.data.sample import object_aware_mask

    root, _ = housecat
    dataset = PoseDataset(HouseCat6D(root), "test", SampleConfig(fill_depth=False), train=False)
    batch = default_collate([dataset[0], dataset[1]])
    points = batch["points"].clone()
    points[:, :10] += 0.5  # half a metre off the object
    mask = object_aware_mask(
        points, batch["rotation"], batch["translation"], batch["size"], batch["model_points"]
    )
    assert mask.shape == (2, 1024) and not mask[:, :10].any() and mask[:, 10:].all()
