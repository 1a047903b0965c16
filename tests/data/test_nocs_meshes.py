"""NOCS CAD meshes (prototypes stage) and mug handle visibility, on the REAL275-style fixture.

The fixture's model pickles are surface samples of the same NOCS meshes its ``obj_models``
folders hold (REAL metric, CAMERA z-negated), so a mesh in the reader's frame lies on its
model cloud: median distance of the cloud to the mesh surface < 1e-4 (NOCS units, the
diagonal is 1), against ≈ 0.05 for the wrong frame.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from gce.data.datasets import PoseDataset
from gce.data.nocs import NOCS
from gce.data.sample import SampleConfig
from gce.errors import DataError
from gce.ssr.prototypes import load_instance_mesh, reader_has_meshes
from gce.tasks.pose import image_result

CONFIG = SampleConfig(num_points=256, fill_depth=False)


def _surface_distance(mesh: trimesh.Trimesh, cloud: np.ndarray) -> float:
    _, distance, _ = trimesh.proximity.closest_point(mesh, cloud[::8])
    return float(np.median(distance))


@pytest.mark.parametrize("mug_frame", ["spd", "nocs"])
@pytest.mark.parametrize(
    "model_id", ["bottle_a_norm", "mug_a_norm", "mug_b_norm", "c0ffee00bottle", "c0ffee00mug"]
)
def test_meshes_lie_on_the_model_clouds(nocs, model_id: str, mug_frame: str) -> None:
    root, _ = nocs
    source = "camera" if model_id.startswith("c0ffee") else "real"
    reader = NOCS(root, source=source, test_masks="gt", mug_frame=mug_frame)
    mesh = reader.model_mesh(model_id)
    cloud = reader.dense_cloud(model_id)
    assert _surface_distance(mesh, cloud) < 1e-4
    if model_id.startswith(("mug", "c0ffee00mug")):  # the other mug frame is far away
        other = NOCS(root, source=source, mug_frame="nocs" if mug_frame == "spd" else "spd")
        assert _surface_distance(other.model_mesh(model_id), cloud) > 1e-2


def test_prototypes_read_the_training_meshes(nocs) -> None:
    root, _ = nocs
    reader = NOCS(root)
    assert reader_has_meshes(reader)
    for model_id, category in reader.training_instances():
        instance = load_instance_mesh(reader, model_id, category, "nocs")
        stage1_cloud = reader.dense_cloud(model_id) / np.linalg.norm(reader.model_size(model_id))
        assert _surface_distance(instance.mesh, stage1_cloud) < 1e-4  # the stage-1 frame


def test_missing_meshes_are_reported(nocs, tmp_path: Path) -> None:
    root, _ = nocs
    with pytest.raises(DataError, match="no CAD mesh of model nowhere_norm"):
        NOCS(root).model_mesh("nowhere_norm")
    assert not reader_has_meshes(NOCS(tmp_path))


@pytest.mark.parametrize("test_masks", ["gt", "segmentation"])
def test_handle_visibility_reaches_the_result_files(nocs, test_masks: str) -> None:
    root, truth = nocs
    dataset = PoseDataset(NOCS(root, test_masks=test_masks), "test", CONFIG, train=False)
    keys = sorted({record.key for record in dataset.frames})
    assert len(keys) == 2
    for key in keys:
        expected = truth[key]["handle_visibility"].tolist()
        assert dataset.frame_handle_visibility(key) == expected
        result = image_result(
            dataset.frame_ground_truth(key), [], dataset.frame_handle_visibility(key)
        )
        assert result["gt_handle_visibility"].tolist() == expected
    assert [truth[k]["handle_visibility"][1] for k in keys] == [1, 0]  # both cases occur


def test_training_frames_and_other_readers_count_every_handle_visible(nocs) -> None:
    root, _ = nocs
    dataset = PoseDataset(NOCS(root, test_masks="gt"), "train", CONFIG, train=False)
    key = dataset.frames[0].key
    assert dataset.frame_handle_visibility(key) == [1, 1]
    assert image_result(dataset.frame_ground_truth(key), [])["gt_handle_visibility"].tolist() == [
        1,
        1,
    ]
    with pytest.raises(ValueError, match="1 handle visibilities for 2 GT objects"):
        image_result(dataset.frame_ground_truth(key), [], [1])
