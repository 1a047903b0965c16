"""The NOCS reader on the REAL275-style fixture (points within 3 mm median of the posed
1024-point model: depth rounding plus the cloud's ≈3 mm spacing)."""

import shutil

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from gce.cli import main
from gce.data.datamodules import DataConfig, make_reader
from gce.data.datasets import PoseDataset
from gce.data.nocs import NOCS, REAL_INTRINSICS
from gce.data.records import read_depth_mm
from gce.data.sample import SampleConfig
from gce.errors import DataError, UserError
from helpers.dataset_writers.nocs import CAMERA_TRAIN, CAMERA_VAL, SPLITS

CONFIG = SampleConfig(num_points=512, fill_depth=False)


def _median_distance(sample):
    posed = (
        sample["model_points"].numpy() @ sample["rotation"].numpy().T
        + sample["translation"].numpy()
    )
    return float(np.median(cKDTree(posed).query(sample["points"].numpy())[0]))


@pytest.mark.parametrize("mug_frame", ["spd", "nocs"])
def test_model_pose_and_points_agree_in_both_mug_frames(nocs, mug_frame):
    root, _ = nocs
    reader = NOCS(root, test_masks="gt", mug_frame=mug_frame)
    for split in ("train", "test"):
        dataset = PoseDataset(reader, split, CONFIG, train=False)
        assert len(dataset) == 4
        for i in range(len(dataset)):
            sample = dataset[i]
            assert _median_distance(sample) < 3e-3, (split, sample["model_id"], mug_frame)


def test_labels_give_metric_size_and_fixed_real_intrinsics(nocs):
    root, truth = nocs
    reader = NOCS(root, test_masks="gt")
    record = reader.load_labels(reader.frames("train")[0])
    assert record.intrinsics == REAL_INTRINSICS
    labels = truth[record.key]["labels"]
    bottle = record.gt[0]
    np.testing.assert_allclose(bottle.size, labels["scales"][0] * labels["sizes"][0], rtol=1e-6)
    np.testing.assert_array_equal(bottle.rotation, labels["rotations"][0])
    # training mug poses are SPD re-labelled (t' = t - s R T0): not the box centre
    mug_t = truth[record.key]["objects"][1].translation
    assert np.linalg.norm(record.gt[1].translation - mug_t) > 1e-3


def test_mug_frames_describe_the_same_camera_points(nocs):
    root, _ = nocs
    spd = NOCS(root, test_masks="gt", mug_frame="spd")
    nocs_frame = NOCS(root, test_masks="gt", mug_frame="nocs")
    a = spd.load_labels(spd.frames("test")[0]).gt[1]
    b = nocs_frame.load_labels(nocs_frame.frames("test")[0]).gt[1]
    cloud_a = spd.model_cloud(a.model_id) * a.model_scale @ a.rotation.T + a.translation
    cloud_b = nocs_frame.model_cloud(b.model_id) * b.model_scale @ b.rotation.T + b.translation
    assert np.median(cKDTree(cloud_a).query(cloud_b)[0]) < 2e-3


def test_segmentation_results_give_detections_and_the_frame_gt(nocs):
    root, truth = nocs
    reader = NOCS(root, test_masks="segmentation")
    dataset = PoseDataset(reader, "test", CONFIG, train=False)
    assert len(dataset) == 4
    sample = dataset[1]
    assert sample["gt_index"].item() == -1 and np.isnan(sample["rotation"].numpy()).all()
    assert sample["score"].item() == pytest.approx(0.8) and sample["category"].item() == 5
    key = sample["image_key"]
    gt = dataset.frame_ground_truth(key)
    for g, obj in zip(gt, truth[key]["objects"], strict=True):
        np.testing.assert_allclose(g.rotation, obj.rotation, atol=1e-5)
        np.testing.assert_allclose(g.translation, obj.translation, atol=1e-6)
        assert g.model_scale == pytest.approx(obj.scale, rel=1e-5)
    record = next(r for r in dataset.frames if r.key == key)
    assert record.handle_visibility == [1, 1]


def test_training_instances_are_the_training_models(nocs):
    root, _ = nocs
    assert NOCS(root).training_instances() == [("bottle_a_norm", 0), ("mug_a_norm", 5)]


def test_camera_real_training_instances_are_both_training_pickles_only(nocs):
    root, _ = nocs
    reader = make_reader(DataConfig(root=str(root), format="nocs", source="camera+real"))
    assert reader.source == "real" and reader.shape_sources == ("camera", "real")
    ids = [m for m, _ in reader.training_instances()]
    expected = [*CAMERA_TRAIN.values(), *SPLITS["train"]]
    assert sorted(ids) == sorted(expected)
    evaluation = set(SPLITS["test"]) | set(CAMERA_VAL.values())  # real_test, camera_val
    assert evaluation <= set(reader.models()) and not evaluation & set(ids)
    categories = dict(reader.training_instances())
    assert categories["c0ffee00bottle"] == 0 and categories["c0ffee00mug"] == 5


@pytest.mark.parametrize("sources", [("real", "test"), ("camera", "val"), (), ("real", "real")])
def test_shape_sources_refuse_evaluation_pickles(nocs, sources):
    with pytest.raises(UserError, match=r"camera_train\.pkl and real_train\.pkl only"):
        NOCS(nocs[0], shape_sources=sources)


def test_check_passes_and_reports_missing_files(nocs, tmp_path):
    root, _ = nocs
    assert NOCS(root).check().ok
    assert NOCS(root, shape_sources=("camera", "real")).check().ok
    assert NOCS(tmp_path).check().counts  # empty folder: lists and models missing


def test_data_check_reports_missing_meshes(nocs, tmp_path, capsys):
    copy = tmp_path / "nocs"
    shutil.copytree(nocs[0], copy)
    shutil.rmtree(copy / "obj_models" / "train")  # the CAMERA meshes
    assert main(["data", "check", str(copy), "--format", "nocs"]) == 0  # REAL: all there
    capsys.readouterr()
    assert main(["data", "check", str(copy), "--format", "nocs", "--source", "camera+real"]) == 1
    out = capsys.readouterr().out
    assert "2  missing CAD mesh" in out and "c0ffee00" in out


def test_camera_encoded_depth_is_decoded(tmp_path):
    depth = np.array([[0, 700], [32001, 1234]], dtype=np.int64)
    encoded = np.zeros((2, 2, 3), np.uint8)
    encoded[:, :, 1], encoded[:, :, 2] = depth // 256, depth % 256
    cv2.imwrite(str(tmp_path / "d.png"), encoded)
    decoded = read_depth_mm(tmp_path / "d.png")
    np.testing.assert_array_equal(decoded, [[0, 700], [0, 1234]])
    assert decoded.dtype == np.uint16


def test_camera_source_reads_the_composed_depth(tmp_path):
    reader = NOCS(tmp_path, source="camera", test_masks="gt")
    (tmp_path / "camera").mkdir()
    (tmp_path / "camera" / "val_list.txt").write_text("val/00000/0003\n")
    record = reader.frames("test")[0]
    assert record.depth_path == tmp_path / "camera_full_depths" / "val/00000/0003_composed.png"
    assert record.intrinsics.fx == 577.5 and record.key == "camera/val/00000/0003"


def test_missing_root_suggests_check(tmp_path):
    with pytest.raises(DataError, match="gce data check"):
        NOCS(tmp_path / "absent").frames("train")


def test_camera_train_frames_use_the_composed_depth_and_camera_intrinsics(nocs):
    root, _ = nocs
    reader = NOCS(root, source="camera")
    assert reader.training_instances() == [("c0ffee00bottle", 0), ("c0ffee00mug", 5)]
    dataset = PoseDataset(reader, "train", CONFIG, train=False)
    for i in range(len(dataset)):
        sample = dataset[i]
        assert sample["intrinsics"][0].item() == 577.5
        assert _median_distance(sample) < 3e-3, sample["model_id"]
