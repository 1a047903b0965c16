"""Qualitative figures: predicted (red) vs GT (green) boxes, keypoint NOCS-error overlays."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from test_export import Trained, train_and_export

from gce.data.records import read_rgb
from gce.viz.overlays import (
    GT_COLOR,
    PRED_COLOR,
    draw_prediction_overlay,
    keypoint_nocs_error_overlay,
    save_and_log_images,
)

K = np.array([[200.0, 0.0, 80.0], [0.0, 200.0, 60.0], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="session")
def trained(tmp_path_factory: pytest.TempPathFactory, synthcat_root: Path) -> Trained:
    return train_and_export(tmp_path_factory, synthcat_root)


def _has_colour(image: np.ndarray, colour: tuple[int, int, int]) -> bool:
    return bool((image == np.array(colour, np.uint8)).all(axis=-1).any())


def test_prediction_overlay_draws_gt_green_and_prediction_red_on_a_copy() -> None:
    rgb = np.zeros((120, 160, 3), np.uint8)
    gt = [{"R": np.eye(3), "t": np.array([-0.1, 0.0, 0.6]), "size": np.full(3, 0.1)}]
    pred = [
        {"R": np.eye(3), "t": np.array([0.1, 0.0, 0.6]), "size": np.full(3, 0.1), "category": "cup"}
    ]
    image = draw_prediction_overlay(rgb, K, gt, pred)
    assert not rgb.any()  # the input is untouched
    assert _has_colour(image, GT_COLOR) and _has_colour(image, PRED_COLOR)
    left, right = image[:, :80], image[:, 80:]
    assert _has_colour(left, GT_COLOR) and not _has_colour(left, PRED_COLOR)
    assert _has_colour(right, PRED_COLOR) and not _has_colour(right, GT_COLOR)
    assert not draw_prediction_overlay(rgb, K, [], []).any()


def test_keypoints_are_coloured_by_their_nocs_error() -> None:
    rotation, translation, size = np.eye(3), np.array([0.0, 0.0, 0.6]), np.full(3, 0.1)
    keypoints = translation + np.array([[-0.05, 0.02, 0.0], [0.05, 0.02, 0.0]])
    nocs_gt = (keypoints - translation) @ rotation / np.linalg.norm(size)
    predicted = nocs_gt + np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]])
    rgb = np.zeros((120, 160, 3), np.uint8)
    image, errors = keypoint_nocs_error_overlay(
        rgb, K, keypoints, predicted, rotation, translation, size, max_error=0.2
    )
    np.testing.assert_allclose(errors, [0.0, 0.5], atol=1e-12)
    (u0, v0), (u1, v1) = np.round(keypoints[:, :2] / 0.6 * 200 + [80, 60]).astype(int)
    exact, wrong = image[v0, u0].astype(int), image[v1, u1].astype(int)
    assert exact[2] > 100 and exact[0] < 50  # blue: no error
    assert wrong[0] > 100 and wrong[2] < 50  # red: error beyond max_error


class _ImageLogger:
    def __init__(self) -> None:
        self.logged: list[tuple[str, int]] = []

    def log_image(self, key: str, images: list[np.ndarray], step: int) -> None:
        self.logged.append((key, step))


def test_images_are_saved_and_given_to_image_loggers_only(tmp_path: Path) -> None:
    logger = _ImageLogger()
    image = np.full((8, 8, 3), (255, 0, 0), np.uint8)
    written = save_and_log_images({"a": image}, tmp_path / "epoch_0003", [object(), logger], 7)
    assert written == [tmp_path / "epoch_0003" / "a.png"]
    assert (read_rgb(written[0]) == image).all()
    assert logger.logged == [("val_images/a", 7)]


def test_validation_epochs_save_box_and_nocs_figures(trained: Trained) -> None:
    folder = trained.run_dir / "images" / "epoch_0000"
    boxes = sorted(folder.glob("*_boxes.png"))
    nocs = sorted(folder.glob("*_nocs.png"))
    assert [p.name for p in boxes] == ["val_scene1_000000_boxes.png", "val_scene1_000001_boxes.png"]
    assert len(nocs) == 2
    image = cv2.imread(str(boxes[0]))[:, :, ::-1]
    assert _has_colour(image, PRED_COLOR) or _has_colour(image, GT_COLOR)
