import shutil

import numpy as np
import pytest

from gce.data.housecat6d import HouseCat6D
from gce.errors import DataError


def test_check_passes_on_the_fixture(housecat):
    root, _ = housecat
    report = HouseCat6D(root).check()
    assert report.ok, report.counts
    assert report.checked["frames"] == 8 and report.checked["models"] == 6


def test_labels_round_trip(housecat):
    root, written = housecat
    reader = HouseCat6D(root)
    for split in ("train", "val", "test"):
        for record in reader.frames(split):
            labels = written[record.key]
            reader.load_labels(record)
            assert len(record.gt) == len(labels["instance_ids"])
            for i, inst in enumerate(record.gt):
                assert inst.category == labels["class_ids"][i] - 1
                assert inst.mask_value == labels["instance_ids"][i]
                assert inst.bbox == tuple(labels["bboxes"][i])
                np.testing.assert_array_equal(inst.rotation, labels["rotations"][i])
                np.testing.assert_array_equal(inst.translation, labels["translations"][i])
                np.testing.assert_array_equal(inst.size, labels["gt_scales"][i])
                assert inst.model_id.split("-")[0] == reader.categories[inst.category]


def test_model_ids_fall_back_to_meta_when_model_list_is_missing(housecat):
    root, _ = housecat
    reader = HouseCat6D(root)
    record = next(r for r in reader.frames("train") if r.key.startswith("scene02"))
    assert [i.model_id for i in reader.load_labels(record).gt] == ["box-a", "bottle-a"]


def test_training_instances_come_only_from_training_scenes(housecat):
    root, _ = housecat
    instances = HouseCat6D(root).training_instances()
    assert instances == [("box-a", 0), ("bottle-a", 1), ("cup-a", 3)]


def test_splits_are_separated_by_folder_name(housecat):
    root, _ = housecat
    reader = HouseCat6D(root)
    assert {r.key.split("/")[0] for r in reader.frames("train")} == {"scene01", "scene02"}
    assert {r.key.split("/")[0] for r in reader.frames("val")} == {"val_scene1"}
    assert {r.key.split("/")[0] for r in reader.frames("test")} == {"test_scene1"}


def test_model_size_is_twice_the_max_vertex(housecat):
    root, _ = housecat
    size = HouseCat6D(root).model_size("box-a")
    np.testing.assert_allclose(size, [0.08, 0.05, 0.04], atol=1e-6)


def test_missing_root_names_the_path_and_suggests_check(tmp_path):
    with pytest.raises(DataError, match="gce data check") as info:
        HouseCat6D(tmp_path / "nope").frames("train")
    assert "nope" in str(info.value)


def test_check_reports_missing_and_corrupt_files(housecat, tmp_path):
    root, _ = housecat
    copy = tmp_path / "hc"
    shutil.copytree(root, copy)
    (copy / "scene01" / "depth" / "000001.png").unlink()
    (copy / "scene02" / "labels" / "000000_label.pkl").write_bytes(b"not a pickle")
    (copy / "obj_models_small_size_final" / "cup" / "cup-a.obj").unlink()
    report = HouseCat6D(copy).check()
    assert report.counts == {"missing depth image": 1, "bad label pickle": 1, "missing mesh": 1}
