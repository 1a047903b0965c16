"""Bad input (docs/robustness.md): each case through ``gce.cli.main`` in this process exits with
code 2,
prints one paragraph naming the file or key and how to fix it, and no traceback.

docs/robustness.md lists these cases (by id) beside the ones other tests already cover.
"""

from __future__ import annotations

import os
import pickle
import shutil
from collections.abc import Callable
from importlib.metadata import EntryPoint
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
import pytest
import torch

from gce import safe_pickle
from gce.cli import main
from gce.config import recipe as recipe_module
from gce.metrics.results_io import write_result
from gce.metrics.synthetic import make_results
from gce.registry import GROUPS, Registry, _installed_entries
from helpers.cli_errors import assert_input_error
from helpers.tiny_recipes import TINY_POSE

FRAME = "test_scene1/000000"


class Setup(NamedTuple):
    """What the cases share: the tiny SynthCat, one of its frames, a tiny model file."""

    root: Path
    recipe: Path
    network: Path
    model: Path
    mask: Path
    category: str


class Case(NamedTuple):
    argv: list[str]
    expected: list[str]  # every one must be in the message (file or key, and the fix)


@pytest.fixture(scope="module")
def setup(synthcat_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Setup:
    """An untrained tiny network exported as a model file, and one object's mask."""
    from gce.config.recipe import load_recipe
    from gce.delivery.export import build_from_recipe, export_model

    folder = tmp_path_factory.mktemp("bad_input")
    recipe = folder / "tiny.yaml"
    recipe.write_text(TINY_POSE.format(runs=folder / "runs", root=synthcat_root))
    torch.manual_seed(0)
    network, categories, _ = build_from_recipe(load_recipe(recipe))
    torch.save(network.state_dict(), folder / "network.pt")
    model = export_model(folder / "network.pt", folder / "model.pt", recipe=recipe)
    scene, stem = FRAME.split("/")
    labels = safe_pickle.load(synthcat_root / scene / "labels" / f"{stem}_label.pkl")
    instances = cv2.imread(str(synthcat_root / scene / "instance" / f"{stem}.png"))[:, :, 2]
    mask = folder / "mask.png"
    cv2.imwrite(str(mask), (instances == labels["instance_ids"][0]).astype(np.uint8) * 255)
    category = categories[int(labels["class_ids"][0]) - 1]
    return Setup(synthcat_root, recipe, folder / "network.pt", model, mask, category)


def _frame_file(root: Path, folder: str) -> Path:
    scene, stem = FRAME.split("/")
    if folder == "labels":
        return root / scene / "labels" / f"{stem}_label.pkl"
    if folder == "intrinsics":
        return root / scene / "intrinsics.txt"
    return root / scene / folder / f"{stem}.png"


# ----------------------------------------------------------------------------- gce evaluate
def _results(tmp: Path) -> Path:
    folder = tmp / "results"
    for index, result in enumerate(make_results(0, "nocs", 3)):
        write_result(folder / f"{index:04d}.pkl", result)
    return folder


def _evaluate(folder: Path) -> list[str]:
    return ["evaluate", str(folder), "--protocol", "nocs"]


def corrupt_result_pickle(s: Setup, tmp: Path) -> Case:
    folder = _results(tmp)
    (folder / "0001.pkl").write_bytes(os.urandom(64))
    return Case(_evaluate(folder), [f"{folder / '0001.pkl'}: not a readable pickle", "re-gen"])


def truncated_result_pickle(s: Setup, tmp: Path) -> Case:
    folder = _results(tmp)
    data = (folder / "0002.pkl").read_bytes()
    (folder / "0002.pkl").write_bytes(data[: len(data) // 2])
    return Case(_evaluate(folder), [f"{folder / '0002.pkl'}: not a readable pickle", "truncated"])


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def pickle_with_code(s: Setup, tmp: Path) -> Case:
    folder = _results(tmp)
    (folder / "0000.pkl").write_bytes(pickle.dumps({"gt_class_ids": _Evil()}))
    expected = [f"{folder / '0000.pkl'}: refused to unpickle", "system'", "do not trust it"]
    return Case(_evaluate(folder), expected)


def _rewrite(folder: Path, change: Callable[[dict], None]) -> Path:
    path = folder / "0000.pkl"
    result = safe_pickle.load(path)
    change(result)
    path.write_bytes(pickle.dumps(result, protocol=4))
    return path


def result_with_wrong_shape(s: Setup, tmp: Path) -> Case:
    folder = _results(tmp)
    path = _rewrite(folder, lambda r: r.update(gt_RTs=r["gt_RTs"][:, :3]))
    return Case(_evaluate(folder), [f"{path}: key 'gt_RTs' has shape"])


def result_class_id_out_of_range(s: Setup, tmp: Path) -> Case:
    folder = _results(tmp)
    path = _rewrite(folder, lambda r: r.update(pred_class_ids=r["pred_class_ids"] + 10))
    return Case(_evaluate(folder), [str(path), "class id", "--protocol"])


def results_folder_without_pickles(s: Setup, tmp: Path) -> Case:
    (tmp / "empty").mkdir()
    (tmp / "empty" / "notes.txt").write_text("no results here")
    return Case(_evaluate(tmp / "empty"), [f"{tmp / 'empty'}", "no result pickles"])


# ----------------------------------------------------------------------------- recipes, plugins
def _fake_recipe(tmp: Path, extra: str = "", fusion: str = "fake_fusion") -> Path:
    path = tmp / "r.yaml"
    path.write_text(
        "stages: [pose]\npose:\n  image_encoder: {name: fake_points}\n"
        f"  point_encoder: {{name: fake_points}}\n  prior: {{name: fake_prior}}\n"
        f"  fusion: {{name: {fusion}}}\n{extra}"
    )
    return path


def recipe_typo(s: Setup, tmp: Path) -> Case:
    path = _fake_recipe(tmp, "  epohcs: 3\n")
    return Case(["config", str(path)], ["pose.epohcs", str(path), "Did you mean 'epochs'"])


def recipe_wrong_type(s: Setup, tmp: Path) -> Case:
    path = _fake_recipe(tmp, "  epochs: many\n")
    return Case(["config", str(path)], ["pose.epochs", "many", str(path)])


def unknown_plugin_name(s: Setup, tmp: Path) -> Case:
    path = _fake_recipe(tmp, fusion="fake_fuson")
    expected = ["unknown name 'fake_fuson'", "Did you mean 'fake_fusion'", "gce plugins"]
    return Case(["config", str(path)], expected)


def plugin_raising_on_import(s: Setup, tmp: Path) -> Case:
    path = _fake_recipe(tmp, fusion="broken")
    expected = ["plugin 'broken'", "'gce-broken' 9.9 failed to import", "libfancy.so", "reinstall"]
    return Case(["config", str(path)], expected)


def plugin_raising_in_init(s: Setup, tmp: Path) -> Case:
    recipe = tmp / "flaky.yaml"
    text = s.recipe.read_text().replace(
        "fusion: {name: none, feature_dim: 32}", "fusion: {name: flaky}"
    )
    recipe.write_text(text)
    argv = ["export", str(s.network), "--recipe", str(recipe), "--out", str(tmp / "m.pt")]
    expected = ["plugin 'flaky'", "'gce-flaky' 0.3 failed while building", "libflaky_ops.so"]
    return Case(argv, [*expected, "reinstall that distribution"])


def missing_encoder_weights(s: Setup, tmp: Path) -> Case:
    recipe = tmp / "dinov2.yaml"
    encoder = (
        "image_encoder: {name: vit_demo, embed_dim: 24, depth: 1, num_heads: 2, image_size: 56}"
    )
    missing = tmp / "dinov2_vits14_pretrain.pth"
    recipe.write_text(
        s.recipe.read_text().replace(
            encoder, f"image_encoder: {{name: dinov2_vits14, weights: {missing}}}"
        )
    )
    argv = ["export", str(s.network), "--recipe", str(recipe), "--out", str(tmp / "m.pt")]
    return Case(argv, [f"{missing} does not exist", "never downloads weights", "weights:"])


def missing_model_file(s: Setup, tmp: Path) -> Case:
    argv = _predict(s, tmp, model=tmp / "model.pt")
    return Case(argv, [f"{tmp / 'model.pt'}: no such model file", "gce export"])


def checkpoint_of_another_configuration(s: Setup, tmp: Path) -> Case:
    recipe = tmp / "wider.yaml"
    recipe.write_text(s.recipe.read_text().replace("pose_hidden: 32", "pose_hidden: 48"))
    argv = ["export", str(s.network), "--recipe", str(recipe), "--out", str(tmp / "m.pt")]
    expected = [str(s.network), "another configuration: parameter '", "in the file but"]
    return Case(argv, [*expected, "Pass the recipe the network was trained with"])


def foreign_checkpoint(s: Setup, tmp: Path) -> Case:
    path = tmp / "foreign.ckpt"
    torch.save([1, 2, 3], path)
    argv = ["export", str(path), "--recipe", str(s.recipe), "--out", str(tmp / "m.pt")]
    return Case(argv, [f"{path}: not a checkpoint"])


# ----------------------------------------------------------------------------- dataset files
def _dataset(s: Setup, tmp: Path) -> Path:
    root = tmp / "synthcat"
    shutil.copytree(s.root, root)
    return root


def _show(root: Path, tmp: Path) -> list[str]:
    return [
        "data",
        "show",
        str(root),
        "--split",
        "test",
        "--index",
        "0",
        "--out",
        str(tmp / "x.png"),
    ]


def corrupt_dataset_png(s: Setup, tmp: Path) -> Case:
    root = _dataset(s, tmp)
    path = _frame_file(root, "rgb")
    path.write_bytes(path.read_bytes()[:100])
    return Case(_show(root, tmp), [f"{path}: cannot read the image", "Re-download or re-generate"])


def truncated_label_pickle(s: Setup, tmp: Path) -> Case:
    root = _dataset(s, tmp)
    path = _frame_file(root, "labels")
    path.write_bytes(path.read_bytes()[:-40])
    return Case(_show(root, tmp), [f"{path}: not a readable pickle", "re-generate"])


def _relabel(s: Setup, tmp: Path, change: Callable[[dict], None]) -> tuple[Path, Path]:
    root = _dataset(s, tmp)
    path = _frame_file(root, "labels")
    labels = safe_pickle.load(path)
    change(labels)
    path.write_bytes(pickle.dumps(labels, protocol=4))
    return root, path


def labels_with_wrong_shape(s: Setup, tmp: Path) -> Case:
    root, path = _relabel(s, tmp, lambda d: d.update(rotations=np.asarray(d["rotations"])[:, :2]))
    expected = [f"{path}: 'rotations' of object 0 has shape (2, 3), expected (3, 3)", "Fix"]
    return Case(_show(root, tmp), expected)


def labels_of_different_lengths(s: Setup, tmp: Path) -> Case:
    root, path = _relabel(s, tmp, lambda d: d.update(bboxes=np.asarray(d["bboxes"])[:1]))
    return Case(_show(root, tmp), [f"{path}: label arrays differ in length", "Re-generate"])


def label_class_id_out_of_range(s: Setup, tmp: Path) -> Case:
    root, path = _relabel(s, tmp, lambda d: d.update(class_ids=np.asarray([11, 2, 4])))
    return Case(_show(root, tmp), [f"{path}: class id 11 of object 0 is outside 1..10", "Fix"])


def _fit_with_blank(s: Setup, tmp: Path, folder: str, dtype: type) -> Case:
    root = _dataset(s, tmp)
    for path in root.glob(f"scene*/{folder}/*.png"):
        cv2.imwrite(str(path), np.zeros((120, 160), dtype))
    recipe = tmp / "blank.yaml"
    recipe.write_text(TINY_POSE.format(runs=tmp / "runs", root=root))
    expected = ["every sample of a batch was left out (scene0", "no instance with valid depth"]
    return Case(["fit", str(recipe)], [*expected, f"gce data check {root}", "fix or remove"])


def empty_masks_in_training_frames(s: Setup, tmp: Path) -> Case:
    return _fit_with_blank(s, tmp, "instance", np.uint8)


def zero_depth_in_training_frames(s: Setup, tmp: Path) -> Case:
    return _fit_with_blank(s, tmp, "depth", np.uint16)


def missing_dataset_root(s: Setup, tmp: Path) -> Case:
    root = tmp / "nowhere"
    return Case(_show(root, tmp), [str(root), "missing", "gce data check"])


# ----------------------------------------------------------------------------- gce predict
def _predict(s: Setup, tmp: Path, **changed: Path | str) -> list[str]:
    files = {
        "model": s.model,
        "rgb": _frame_file(s.root, "rgb"),
        "depth": _frame_file(s.root, "depth"),
        "mask": s.mask,
        "category": s.category,
        "intrinsics": _frame_file(s.root, "intrinsics"),
        "out": tmp / "out",
    }
    files.update(changed)
    return ["predict", *[item for key, value in files.items() for item in (f"--{key}", str(value))]]


def truncated_input_png(s: Setup, tmp: Path) -> Case:
    path = tmp / "rgb.png"
    path.write_bytes(_frame_file(s.root, "rgb").read_bytes()[:200])
    return Case(_predict(s, tmp, rgb=path), [f"{path}: cannot read the image"])


def empty_mask(s: Setup, tmp: Path) -> Case:
    path = tmp / "empty.png"
    cv2.imwrite(str(path), np.zeros((120, 160), np.uint8))
    return Case(_predict(s, tmp, mask=path), [str(path), "the mask of object 1 is empty"])


def all_zero_depth(s: Setup, tmp: Path) -> Case:
    path = tmp / "zero.png"
    cv2.imwrite(str(path), np.zeros((120, 160), np.uint16))
    return Case(
        _predict(s, tmp, depth=path), [str(path), "every depth value is zero", "millimetres"]
    )


def nan_depth(s: Setup, tmp: Path) -> Case:
    path = tmp / "depth.npy"
    np.save(path, np.full((120, 160), np.nan, np.float32))
    return Case(
        _predict(s, tmp, depth=path), [str(path), "every depth value is zero or not a number"]
    )


def depth_of_another_size(s: Setup, tmp: Path) -> Case:
    path = tmp / "small.png"
    cv2.imwrite(str(path), np.full((60, 80), 500, np.uint16))
    return Case(_predict(s, tmp, depth=path), [f"{path}: the image is (80, 60)", "same size"])


def intrinsics_of_another_image_size(s: Setup, tmp: Path) -> Case:
    path = tmp / "K_full_resolution.txt"
    path.write_text("577.5 0 319.5\n0 577.5 239.5\n0 0 1\n")  # a 640x480 camera, 160x120 images
    expected = [f"{path} (for ", "the principal point (cx, cy) = (319.5, 239.5)", "160x120 image"]
    return Case(_predict(s, tmp, intrinsics=path), [*expected, "Use the camera matrix of this"])


def unknown_category(s: Setup, tmp: Path) -> Case:
    return Case(
        _predict(s, tmp, category="giraffe"),
        ["--category", "'giraffe' is not one", "name one of them"],
    )


CASES: dict[str, Callable[[Setup, Path], Case]] = {
    f.__name__: f
    for f in (
        corrupt_result_pickle,
        truncated_result_pickle,
        pickle_with_code,
        result_with_wrong_shape,
        result_class_id_out_of_range,
        results_folder_without_pickles,
        recipe_typo,
        recipe_wrong_type,
        unknown_plugin_name,
        plugin_raising_on_import,
        plugin_raising_in_init,
        missing_encoder_weights,
        missing_model_file,
        checkpoint_of_another_configuration,
        foreign_checkpoint,
        corrupt_dataset_png,
        truncated_label_pickle,
        labels_with_wrong_shape,
        labels_of_different_lengths,
        label_class_id_out_of_range,
        empty_masks_in_training_frames,
        zero_depth_in_training_frames,
        missing_dataset_root,
        truncated_input_png,
        empty_mask,
        all_zero_depth,
        nan_depth,
        depth_of_another_size,
        intrinsics_of_another_image_size,
        unknown_category,
    )
}
FAKE_PLUGIN_CASES = {
    "recipe_typo",
    "recipe_wrong_type",
    "unknown_plugin_name",
    "plugin_raising_on_import",
}


@pytest.fixture
def flaky_registry(monkeypatch: pytest.MonkeyPatch) -> None:
    """The installed plugins plus a third-party fusion that raises in ``__init__``."""
    entries = [entry for group in GROUPS for entry in _installed_entries(group)]
    flaky = EntryPoint("flaky", "bad_plugins:FlakyFusion", "gce.fusions")
    registry = Registry(entries=[*entries, (flaky, "gce-flaky", "0.3")], autoload=True)
    monkeypatch.setattr(recipe_module, "get_registry", lambda enabled=(): registry)


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_exits_2_with_one_paragraph_naming_what_and_how(
    case: str,
    setup: Setup,
    tmp_path: Path,
    request: pytest.FixtureRequest,
    capsys: pytest.CaptureFixture[str],
) -> None:
    if case in FAKE_PLUGIN_CASES:
        request.getfixturevalue("fake_registry")
    if case == "plugin_raising_in_init":
        request.getfixturevalue("flaky_registry")
    argv, expected = CASES[case](setup, tmp_path)
    assert_input_error(capsys, argv, expected)
    assert not (tmp_path / "out").exists() and not (tmp_path / "m.pt").exists()
    assert not list(tmp_path.glob("runs/artifacts/*/*"))


def test_debug_shows_the_traceback_of_a_bad_input(
    setup: Setup, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv, _ = empty_mask(setup, tmp_path)
    assert main(["--debug", *argv]) == 2
    assert "Traceback" in capsys.readouterr().err
