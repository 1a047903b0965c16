"""Result pickles: restricted loading, validation errors naming file and key, writing."""

import os
import pickle

import numpy as np
import pytest

from gce.errors import UserError
from gce.metrics.results_io import (
    EvaluationWarning,
    find_result_files,
    load_result,
    load_results,
    validate_result,
    write_result,
)
from gce.metrics.synthetic import make_results


def _valid(seed=0):
    for result in make_results(seed, "nocs", 20):
        if len(result["gt_class_ids"]) >= 2 and len(result["pred_class_ids"]) >= 2:
            return result
    raise AssertionError("no suitable synthetic image")


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_pickle_with_os_system_is_refused(tmp_path):
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"gt_class_ids": _Evil()}))
    with pytest.raises(UserError, match=r"evil\.pkl.*refused.*system"):
        load_result(path)


@pytest.mark.parametrize(
    "payload",
    [
        b"\x80\x04ctypes\nCodeType\n)R.",  # rebuilding a code object
        b"\x80\x04cbuiltins\neval\n(V1\ntR.",  # eval("1")
    ],
)
def test_pickle_with_code_is_refused(tmp_path, payload):
    path = tmp_path / "code.pkl"
    path.write_bytes(payload)
    with pytest.raises(UserError, match=r"code\.pkl.*refused"):
        load_result(path)


def test_write_then_load_round_trip(tmp_path):
    result = _valid()
    path = write_result(tmp_path / "a" / "b.pkl", result)
    loaded = load_result(path, num_classes=6)
    np.testing.assert_array_equal(loaded.pred_RTs, result["pred_RTs"])
    assert loaded.pred_RTs.dtype == result["pred_RTs"].dtype
    np.testing.assert_array_equal(loaded.gt_handle_visibility, result["gt_handle_visibility"])


def test_missing_handle_visibility_defaults_to_ones():
    result = _valid()
    del result["gt_handle_visibility"]
    checked = validate_result(result, "x.pkl")
    np.testing.assert_array_equal(checked.gt_handle_visibility, 1)


@pytest.mark.parametrize(
    ("mutate", "pattern"),
    [
        (lambda r: r.pop("pred_scores"), r"x\.pkl: missing key\(s\) 'pred_scores'"),
        (lambda r: r.update(gt_RTs=r["gt_RTs"][:-1]), r"x\.pkl: key 'gt_RTs' has shape"),
        (lambda r: r.update(pred_scales=r["pred_scales"][:, :2]), r"key 'pred_scales' has shape"),
        (lambda r: r.update(pred_scores=r["pred_scores"][:-1]), r"key 'pred_scores' has shape"),
        (
            lambda r: r.update(gt_handle_visibility=np.ones(99)),
            r"key 'gt_handle_visibility' has shape",
        ),
        (lambda r: r["pred_RTs"].__setitem__((0, 3, 0), 0.5), r"key 'pred_RTs'\[0\] has last row"),
        (lambda r: r.update(pred_class_ids=r["pred_class_ids"] + 10), r"class id .* --protocol"),
        (lambda r: r.update(gt_class_ids=np.array([["a"]])), r"key 'gt_class_ids' holds"),
    ],
)
def test_bad_input_names_file_and_key(mutate, pattern):
    result = _valid()
    mutate(result)
    with pytest.raises(UserError, match=pattern):
        validate_result(result, "x.pkl", num_classes=6)


def test_a_list_instead_of_a_dict_is_refused():
    with pytest.raises(UserError, match="expected one dict per image"):
        validate_result([_valid()], "x.pkl")


def test_nan_values_warn_with_the_file_name():
    result = _valid()
    result["pred_RTs"][0, 0, 0] = np.nan
    with pytest.warns(EvaluationWarning, match=r"x\.pkl: key 'pred_RTs' holds 1 NaN"):
        validate_result(result, "x.pkl")


def test_empty_images_accept_flat_empty_arrays():
    empty = {
        k: np.zeros(0)
        for k in (
            "gt_class_ids",
            "gt_RTs",
            "gt_scales",
            "pred_class_ids",
            "pred_RTs",
            "pred_scales",
            "pred_scores",
        )
    }
    checked = validate_result(empty, "e.pkl")
    assert checked.gt_RTs.shape == (0, 4, 4) and checked.pred_scales.shape == (0, 3)


def test_folders_are_searched_recursively_and_sorted(tmp_path):
    result = _valid()
    for name in ("test_scene2/000001.pkl", "test_scene1/000002.pkl", "test_scene1/000001.pkl"):
        write_result(tmp_path / name, result)
    files = find_result_files(tmp_path)
    assert [f.relative_to(tmp_path).as_posix() for f in files] == [
        "test_scene1/000001.pkl",
        "test_scene1/000002.pkl",
        "test_scene2/000001.pkl",
    ]
    assert len(load_results(tmp_path)) == 3


def test_empty_or_missing_folder_is_a_user_error(tmp_path):
    with pytest.raises(UserError, match=r"no result pickles"):
        find_result_files(tmp_path)
    with pytest.raises(UserError, match="no such file"):
        find_result_files(tmp_path / "nope")


def test_write_result_keeps_extra_keys_and_converts_tensors(tmp_path):
    import torch

    result = _valid()
    result["pred_RTs"] = torch.from_numpy(result["pred_RTs"])
    result["image_path"] = "data/real/test/scene_1/0000"
    result["model_list"] = ["mug_1", "can_2"]
    path = write_result(tmp_path / "r.pkl", result)
    from gce import safe_pickle

    loaded = safe_pickle.load(path)
    assert isinstance(loaded["pred_RTs"], np.ndarray)
    assert loaded["image_path"] == "data/real/test/scene_1/0000"
    assert loaded["model_list"] == ["mug_1", "can_2"]
