"""The restricted unpickler admits numpy data and builtin containers only."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
import pytest

from gce import safe_pickle
from gce.errors import UserError


class Sneaky:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_numpy_and_containers_round_trip(tmp_path: Path) -> None:
    data = {
        "gt_RTs": np.eye(4, dtype=np.float32)[None],
        "ids": np.array([1, 2], np.int32),
        "name": "scene1/000000",
        "scalar": np.float64(2.5),
        "items": [(1, 2.0), {"a": None}],
        "mask": np.zeros((3, 3), dtype=bool),
    }
    path = tmp_path / "r.pkl"
    path.write_bytes(pickle.dumps(data, protocol=4))
    loaded = safe_pickle.load(path)
    assert loaded["name"] == data["name"] and loaded["items"] == data["items"]
    np.testing.assert_array_equal(loaded["gt_RTs"], data["gt_RTs"])
    assert loaded["gt_RTs"].dtype == np.float32 and loaded["scalar"] == 2.5


def test_python2_style_pickle_loads() -> None:
    data = pickle.dumps({"a": np.arange(3)}, protocol=2)
    np.testing.assert_array_equal(safe_pickle.loads(data)["a"], np.arange(3))


def test_code_execution_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"x": Sneaky()}))
    with pytest.raises(safe_pickle.RefusedPickleError) as excinfo:
        safe_pickle.load(path)
    assert "evil.pkl" in str(excinfo.value) and "system" in str(excinfo.value)


def test_truncated_and_missing_files_are_user_errors(tmp_path: Path) -> None:
    path = tmp_path / "cut.pkl"
    path.write_bytes(pickle.dumps({"a": np.arange(100)})[:40])
    with pytest.raises(UserError, match="truncated or corrupt"):
        safe_pickle.load(path)
    with pytest.raises(UserError, match="cannot read"):
        safe_pickle.load(tmp_path / "absent.pkl")
