import shutil
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from gce.data.augment import AugmentConfig
from gce.data.datamodules import HouseCat6DDataModule, NOCSDataModule, ShapeConfig, ShapeDataModule
from gce.data.datasets import EpochSampler
from gce.errors import DataError
from helpers.dataset_writers.nocs import CAMERA_TRAIN, SPLITS


def _config(root, **kw):
    base = dict(
        root=str(root),
        batch_size=2,
        eval_batch_size=2,
        num_workers=0,
        num_points=128,
        image_size=56,
        model_points=64,
    )
    base.update(kw)
    return HouseCat6DDataModule.Config(**base)


def test_train_batches_have_the_documented_format(housecat):
    root, _ = housecat
    dm = HouseCat6DDataModule(_config(root))
    dm.setup("fit")
    assert len(dm.datasets["train"]) == 4  # one item (a random instance) per training image
    assert {r.key.split("/")[0] for r in dm.datasets["val"].frames} == {"val_scene1"}
    batch = next(iter(dm.train_dataloader()))
    assert batch["rgb"].shape == (2, 3, 56, 56) and batch["rgb"].dtype == torch.float32
    assert batch["points"].shape == (2, 128, 3) and batch["choose"].dtype == torch.int64
    assert batch["model_points"].shape == (2, 64, 3) and batch["parts"].shape == (2, 1, 56, 56)
    assert batch["category"].shape == (2,) and batch["rotation"].shape == (2, 3, 3)
    assert len(batch["image_key"]) == 2 and batch["skipped"] == []
    assert (batch["instance_id"] >= 0).all()  # training instances are in the table
    dm.trainer = SimpleNamespace(training=True, validating=False, sanity_checking=False)
    out = dm.on_after_batch_transfer(batch, 0)
    assert not torch.allclose(out["points"], out["points_camera"])
    assert {"aug_rotation", "aug_scale", "aug_translation", "center"} <= set(out)


def test_test_split_is_never_augmented(housecat):
    root, _ = housecat
    dm = HouseCat6DDataModule(_config(root, augment_val=AugmentConfig()))
    dm.setup("test")
    batch = next(iter(dm.test_dataloader()))
    dm.trainer = SimpleNamespace(training=False, validating=False, sanity_checking=False)
    out = dm.on_after_batch_transfer(batch, 0)
    assert torch.equal(out["points"], out["points_camera"])
    assert (out["instance_id"] == -1).all()  # held-out test instances are not in the table


def test_epochs_reshuffle_and_resume_exactly():
    sampler = EpochSampler(10, shuffle=True, seed=3)
    first = list(sampler)
    sampler.set_epoch(1)
    second = list(sampler)
    assert {e for e, _ in second} == {1} and [i for _, i in first] != [i for _, i in second]
    again = EpochSampler(10, shuffle=True, seed=3)
    again.set_epoch(1)
    assert list(again) == second


def test_val_split_may_not_be_the_test_split(housecat):
    root, _ = housecat
    with pytest.raises(DataError, match="leaks"):
        HouseCat6DDataModule(_config(root, val_split="test")).setup("fit")


def test_unreadable_image_names_the_file_or_is_skipped_and_counted(housecat, tmp_path):
    root, _ = housecat
    copy = tmp_path / "hc"
    shutil.copytree(root, copy)
    bad = copy / "scene01" / "rgb" / "000000.png"
    bad.write_bytes(b"garbage")
    dm = HouseCat6DDataModule(_config(copy))
    dm.setup("fit")
    with pytest.raises(DataError, match=str(bad)):
        for _ in dm.train_dataloader():
            pass
    dm = HouseCat6DDataModule(_config(copy, skip_bad=True, batch_size=4))
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert batch["rgb"].shape[0] == 3 and len(batch["skipped"]) == 1
    dm.on_after_batch_transfer(batch, 0)
    assert "1 sample(s) skipped" in dm.skip_summary() and "scene01/000000" in dm.skip_summary()


def test_shape_stage1_gives_training_clouds_resampled_per_epoch(housecat):
    root, _ = housecat
    dm = HouseCat6DDataModule(_config(root)).shape_datamodule(
        stage=1, cloud_points=256, dense_points=2000
    )
    dm.setup("fit")
    assert [m for m, _ in dm.instances] == ["box-a", "bottle-a", "cup-a"]
    a, b = dm.dataset[(0, 0)], dm.dataset[(1, 0)]
    assert a["points"].shape == (256, 3) and a["model_id"] == "box-a"
    assert not torch.equal(a["points"], b["points"])
    extent = 2 * a["points"].abs().max(0).values
    assert torch.linalg.norm(extent).item() == pytest.approx(1.0, abs=0.05)  # NOCS frame
    batch = next(iter(dm.train_dataloader()))
    assert batch["points"].shape == (3, 256, 3) and batch["instance_id"].tolist() != []


def test_shape_stage2_gives_partial_clouds_with_instance_ids(housecat):
    root, _ = housecat
    dm = ShapeDataModule(ShapeConfig(**{**vars(_config(root)), "stage": 2}))
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    table = [m for m, _ in dm.instances]
    assert [table[i] for i in batch["instance_id"].tolist()] == batch["model_id"]


def test_nocs_datamodule_reads_real275_with_segmentation(nocs):
    root, _ = nocs
    dm = NOCSDataModule(
        NOCSDataModule.Config(
            root=str(root),
            batch_size=2,
            eval_batch_size=4,
            num_workers=0,
            num_points=128,
            image_size=56,
        )
    )
    dm.setup(None)
    assert "val" not in dm.datasets
    batch = next(iter(dm.test_dataloader()))
    assert batch["points"].shape == (4, 128, 3) and (batch["gt_index"] == -1).all()
    assert np.isclose(batch["score"].numpy(), [0.9, 0.8, 0.9, 0.8]).all()


def test_camera_plus_real_batches_keep_the_mix(nocs):
    root, _ = nocs
    config = NOCSDataModule.Config(
        root=str(root),
        source="camera+real",
        mix=(3, 1),
        batch_size=4,
        batches_per_epoch=2,
        num_workers=0,
        num_points=64,
        image_size=56,
        model_points=0,
    )
    dm = NOCSDataModule(config)
    dm.setup("fit")
    batches = list(dm.train_dataloader())
    assert len(batches) == 2
    for batch in batches:
        assert batch["mix_part"].tolist() == [0, 0, 0, 1]
        assert [k.split("/")[0] for k in batch["image_key"]] == ["camera"] * 3 + ["real"]
    assert not torch.equal(batches[0]["points"][3], batches[1]["points"][3])  # distinct draws
    # The shape stages and the instance table see CAMERA's training models too.
    ids = {m for m, _ in dm.instances}
    assert ids == set(CAMERA_TRAIN.values()) | set(SPLITS["train"])
    with pytest.raises(DataError, match="sum"):
        bad = NOCSDataModule(
            NOCSDataModule.Config(root=str(root), source="camera+real", batch_size=5)
        )
        bad.setup("fit")
