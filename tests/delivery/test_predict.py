"""Prediction on raw RGB-D frames: ``gce.load_model(...).predict`` and ``gce predict``."""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_export import Trained, train_and_export

import gce
from gce import safe_pickle
from gce.cli import main
from gce.commands import predict as predict_command
from gce.config.recipe import load_recipe
from gce.data.records import read_depth_mm, read_mask, read_rgb
from gce.delivery.predict import PoseModel
from gce.errors import UserError


@pytest.fixture(scope="session")
def trained(tmp_path_factory: pytest.TempPathFactory, synthcat_root: Path) -> Trained:
    return train_and_export(tmp_path_factory, synthcat_root)


@pytest.fixture(scope="module")
def model(trained: Trained) -> PoseModel:
    return gce.load_model(trained.model)


@pytest.fixture(scope="module")
def test_dataset(trained: Trained):
    loaded = load_recipe(trained.recipe)
    datamodule = loaded.recipe.data.build(loaded.registry)
    datamodule.setup("test")
    return datamodule.datasets["test"]


def _frame_files(synthcat_root: Path, frame: str = "000001") -> dict[str, Path]:
    scene = synthcat_root / "test_scene1"
    return {
        "rgb": scene / "rgb" / f"{frame}.png",
        "depth": scene / "depth" / f"{frame}.png",
        "instances": scene / "instance" / f"{frame}.png",
        "intrinsics": scene / "intrinsics.txt",
    }


def _labels(test_dataset, key: str) -> dict[int, str]:
    record = next(r for r in test_dataset.frames if r.key == key)
    test_dataset.reader.load_labels(record)
    names = test_dataset.reader.categories
    return {inst.mask_value: names[inst.category] for inst in record.instances}


def _pose_of(result: dict, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(R, t, size)`` of prediction ``k`` of a standard result dict."""
    transform, scales = result["pred_RTs"][k], result["pred_scales"][k]
    norm = np.linalg.norm(transform[:3, :3], axis=0).mean()
    return transform[:3, :3] / norm, transform[:3, 3], scales * norm


def test_predict_reproduces_the_test_steps_result_files(
    trained: Trained, model: PoseModel, test_dataset
) -> None:
    """Same network, same sample builder, same point draws ⇒ the poses of the test pickles."""
    checked = 0
    for f, record in enumerate(test_dataset.frames):
        items = [(j, i) for j, (frame, i) in enumerate(test_dataset.items) if frame == f]
        instances = read_mask(record.mask_path)
        masks = [instances == record.instances[i].mask_value for _, i in items]
        names = [model.categories[record.instances[i].category] for _, i in items]
        # the test loop's draw of item j: default_rng([data.seed, epoch 0, j])
        generators = [np.random.default_rng([0, 0, j]) for j, _ in items]
        predictions = model.predict(
            read_rgb(record.rgb_path),
            read_depth_mm(record.depth_path),
            record.intrinsics.matrix(),
            masks,
            names,
            generators=generators,
        )
        result = safe_pickle.load(trained.artifact / "results" / f"{record.key}.pkl")
        assert len(result["pred_RTs"]) == len(predictions) > 0
        for k, prediction in enumerate(predictions):
            rotation, translation, size = _pose_of(result, k)
            np.testing.assert_allclose(prediction["R"], rotation, atol=1e-5)
            np.testing.assert_allclose(prediction["t"], translation, atol=1e-6)
            np.testing.assert_allclose(prediction["size"], size, atol=1e-6)
            assert prediction["category"] == names[k]
            checked += 1
    assert checked >= 3


def _args(**kwargs: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    predict_command.add_arguments(parser)
    argv = []
    for key, value in kwargs.items():
        argv += [f"--{key.replace('_', '-')}", str(value)]
    return parser.parse_args(argv)


def test_cli_writes_poses_and_overlay_equal_to_the_api(
    trained: Trained, model: PoseModel, synthcat_root: Path, test_dataset, tmp_path: Path
) -> None:
    files = _frame_files(synthcat_root)
    labels = _labels(test_dataset, "test_scene1/000001")
    spec = ",".join(f"{i}:{c}" for i, c in labels.items())
    args = _args(model=trained.model, out=tmp_path / "out", labels=spec, **files)
    assert predict_command.run(args) == 0
    written = json.loads((tmp_path / "out" / "poses.json").read_text())
    K = np.loadtxt(files["intrinsics"])
    api = model.predict(
        read_rgb(files["rgb"]),
        read_depth_mm(files["depth"]),
        K,
        read_mask(files["instances"]).astype(np.int64),
        labels,
    )
    assert [o["category"] for o in written["objects"]] == [p["category"] for p in api]
    for obj, prediction in zip(written["objects"], api, strict=True):
        np.testing.assert_allclose(obj["R"], prediction["R"], atol=1e-9)
        np.testing.assert_allclose(obj["t"], prediction["t"], atol=1e-9)
        np.testing.assert_allclose(obj["size"], prediction["size"], atol=1e-9)
    overlay = cv2.imread(str(tmp_path / "out" / "overlay.png"))
    assert overlay.shape == read_rgb(files["rgb"]).shape
    assert (overlay != read_rgb(files["rgb"])[:, :, ::-1]).any()  # boxes were drawn


def test_binary_mask_mode_metres_depth_and_four_number_intrinsics_agree(
    trained: Trained, model: PoseModel, synthcat_root: Path, test_dataset, tmp_path: Path
) -> None:
    files = _frame_files(synthcat_root)
    labels = _labels(test_dataset, "test_scene1/000001")
    instance_id, category = next(iter(labels.items()))
    mask = read_mask(files["instances"]) == instance_id
    cv2.imwrite(str(tmp_path / "mask.png"), mask.astype(np.uint8) * 255)
    K = np.loadtxt(files["intrinsics"])
    (tmp_path / "K4.txt").write_text(f"{K[0, 0]} {K[1, 1]} {K[0, 2]} {K[1, 2]}\n")
    args = _args(
        model=trained.model,
        rgb=files["rgb"],
        depth=files["depth"],
        intrinsics=tmp_path / "K4.txt",
        mask=tmp_path / "mask.png",
        category=category,
        out=tmp_path / "out",
    )
    assert predict_command.run(args) == 0
    (written,) = json.loads((tmp_path / "out" / "poses.json").read_text())["objects"]
    rgb, depth_mm = read_rgb(files["rgb"]), read_depth_mm(files["depth"])
    (in_metres,) = model.predict(rgb, depth_mm.astype(np.float32) / 1000.0, K, [mask], [category])
    np.testing.assert_allclose(written["t"], in_metres["t"], atol=1e-5)
    np.testing.assert_allclose(written["R"], in_metres["R"], atol=1e-4)


def test_folder_mode_matches_frames_by_stem(
    trained: Trained, synthcat_root: Path, test_dataset, tmp_path: Path
) -> None:
    folders = {name: tmp_path / name for name in ("rgb", "depth", "inst")}
    for folder in folders.values():
        folder.mkdir()
    for frame in ("000000", "000002"):
        files = _frame_files(synthcat_root, frame)
        shutil.copy(files["rgb"], folders["rgb"] / f"{frame}.png")
        shutil.copy(files["depth"], folders["depth"] / f"{frame}.png")
        shutil.copy(files["instances"], folders["inst"] / f"{frame}.png")
    labels = {
        **_labels(test_dataset, "test_scene1/000000"),
        **_labels(test_dataset, "test_scene1/000002"),
    }
    spec = ",".join(f"{i}:{c}" for i, c in labels.items())
    code = main(
        [
            "predict",
            "--model",
            str(trained.model),
            "--rgb",
            str(folders["rgb"]),
            "--depth",
            str(folders["depth"]),
            "--instances",
            str(folders["inst"]),
            "--labels",
            spec,
            "--intrinsics",
            str(_frame_files(synthcat_root)["intrinsics"]),
            "--out",
            str(tmp_path / "out"),
        ]
    )
    assert code == 0
    for frame in ("000000", "000002"):
        poses = json.loads((tmp_path / "out" / frame / "poses.json").read_text())
        assert poses["frame"] == frame and poses["objects"]
        assert (tmp_path / "out" / frame / "overlay.png").is_file()


@pytest.fixture
def bad_inputs(synthcat_root: Path, tmp_path: Path, test_dataset) -> dict[str, object]:
    files = _frame_files(synthcat_root)
    labels = _labels(test_dataset, "test_scene1/000001")
    instance_id, category = next(iter(labels.items()))
    mask = read_mask(files["instances"]) == instance_id
    cv2.imwrite(str(tmp_path / "mask.png"), mask.astype(np.uint8) * 255)
    return {"files": files, "category": category, "mask": tmp_path / "mask.png"}


def _bad_case(case: str, bad: dict, tmp_path: Path) -> tuple[dict[str, object], str]:
    """CLI arguments for one bad input, and the file or value the error must name."""
    files = bad["files"]
    args: dict[str, object] = {
        "rgb": files["rgb"],
        "depth": files["depth"],
        "intrinsics": files["intrinsics"],
        "mask": bad["mask"],
        "category": bad["category"],
    }
    if case == "unreadable png":
        broken = tmp_path / "broken.png"
        broken.write_bytes(b"\x89PNG\r\n\x1a\n truncated")
        args["rgb"] = broken
        return args, str(broken)
    if case == "size mismatch":
        small = tmp_path / "small_depth.png"
        cv2.imwrite(str(small), np.full((60, 80), 500, np.uint16))
        args["depth"] = small
        return args, str(small)
    if case == "empty mask":
        empty = tmp_path / "empty.png"
        cv2.imwrite(str(empty), np.zeros((120, 160), np.uint8))
        args["mask"] = empty
        return args, f"{empty} (masks): the mask of object 1 is empty"
    if case == "all-zero depth":
        zero = tmp_path / "zero_depth.png"
        cv2.imwrite(str(zero), np.zeros((120, 160), np.uint16))
        args["depth"] = zero
        return args, f"{zero}: every depth value is zero"
    if case == "unknown category":
        args["category"] = "giraffe"
        return args, "'giraffe' is not one of this model's classes"
    bad_k = tmp_path / "K.txt"
    bad_k.write_text("600 600 320\n")
    args["intrinsics"] = bad_k
    return args, str(bad_k)


@pytest.mark.parametrize(
    "case",
    [
        "unreadable png",
        "size mismatch",
        "empty mask",
        "all-zero depth",
        "unknown category",
        "malformed intrinsics",
    ],
)
def test_bad_input_is_a_user_error_naming_the_problem(
    case: str, trained: Trained, bad_inputs: dict, tmp_path: Path
) -> None:
    args, named = _bad_case(case, bad_inputs, tmp_path)
    with pytest.raises(UserError) as error:
        predict_command.run(_args(model=trained.model, out=tmp_path / "out", **args))
    assert named in str(error.value)
    assert not (tmp_path / "out" / "poses.json").exists()


def test_api_rejects_mismatched_masks_and_categories(model: PoseModel) -> None:
    rgb = np.zeros((20, 30, 3), np.uint8)
    depth = np.full((20, 30), 500, np.uint16)
    mask = np.zeros((20, 30), bool)
    mask[5:10, 5:10] = True
    with pytest.raises(UserError, match="2 masks but 1 categories"):
        model.predict(rgb, depth, np.eye(3), [mask, mask], ["cup"])
    with pytest.raises(UserError, match=r"\(H, W, 3\) uint8"):
        model.predict(rgb.astype(np.float32), depth, np.eye(3), [mask], ["cup"])
