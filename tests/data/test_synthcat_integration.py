"""SynthCat output is read by the real HouseCat6D reader (skipped until SynthCat exists)."""

import argparse

import numpy as np
import pytest
from scipy.spatial import cKDTree

synthcat = pytest.importorskip("gce.data.synthcat")

from gce.commands import data as commands  # noqa: E402
from gce.data.datasets import PoseDataset  # noqa: E402
from gce.data.housecat6d import HouseCat6D  # noqa: E402
from gce.data.sample import SampleConfig  # noqa: E402


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    synthcat.generate(
        root,
        scenes=1,
        frames_per_scene=2,
        instances_per_category=1,
        heldout_per_category=1,
        size=(160, 120),
        categories=["box", "bottle", "cup"],
        val_scenes=0,
        test_scenes=1,
        objects_per_scene=(2, 3),
        depth_noise=False,
    )
    return root


def test_synthcat_passes_check_and_is_read_by_the_housecat_reader(synth_root):
    parser = argparse.ArgumentParser()
    commands.add_check_arguments(parser)
    assert commands.run_check(parser.parse_args([str(synth_root)])) == 0
    reader = HouseCat6D(synth_root)
    train = {m for m, _ in reader.training_instances()}
    dataset = PoseDataset(reader, "test", SampleConfig(fill_depth=False), train=False)
    assert len(dataset) > 0
    for i in range(len(dataset)):
        sample = dataset[i]
        assert sample["model_id"] not in train  # held-out instances at test
        assert sample["parts"].shape == (1, 224, 224)
        posed = reader.dense_cloud(sample["model_id"]) @ sample["rotation"].numpy().T
        distance = cKDTree(posed + sample["translation"].numpy()).query(sample["points"].numpy())[0]
        assert np.median(distance) < 3e-3, sample["model_id"]
