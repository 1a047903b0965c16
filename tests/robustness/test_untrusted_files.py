"""Untrusted files (docs/robustness.md): every pickle gce reads goes through the restricted
unpickler,
every ``torch.load`` passes ``weights_only=True`` and every ``np.load`` ``allow_pickle=False``
— checked on the source, so a new loader cannot slip in — and a pickle carrying code is
refused (here through ``gce.safe_pickle``; through the CLI in test_bad_input.py::
...[pickle_with_code]; tests/test_safe_pickle.py and tests/metrics/test_metrics_io.py too)."""

from __future__ import annotations

import ast
import pickle
import types
from pathlib import Path

import pytest

import gce
from gce import safe_pickle
from gce.safe_pickle import RefusedPickleError

SOURCE = Path(gce.__file__).parent
PICKLE_READERS = {"load", "loads", "Unpickler"}


def _calls(path: Path) -> list[tuple[str, str, ast.Call]]:
    """``(module, attribute, call)`` of every ``module.attribute(...)`` call in the file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    return [
        (node.func.value.id, node.func.attr, node)
        for node in ast.walk(tree)
        if isinstance(node, ast.Call)
        and isinstance(node.func, ast.Attribute)
        and isinstance(node.func.value, ast.Name)
    ]


def _keyword(call: ast.Call, name: str) -> object:
    for keyword in call.keywords:
        if keyword.arg == name and isinstance(keyword.value, ast.Constant):
            return keyword.value.value
    return None


def test_every_loader_in_gce_is_restricted() -> None:
    offenders = []
    files = sorted(SOURCE.rglob("*.py"))
    assert len(files) > 50
    for path in files:
        where = path.relative_to(SOURCE.parent)
        for module, attribute, call in _calls(path):
            line = f"{where}:{call.lineno} {module}.{attribute}"
            if module == "pickle" and attribute in PICKLE_READERS and path.name != "safe_pickle.py":
                offenders.append(f"{line}: use gce.safe_pickle")
            if (
                module == "torch"
                and attribute == "load"
                and _keyword(call, "weights_only") is not True
            ):
                offenders.append(f"{line}: pass weights_only=True")
            if (
                module == "np"
                and attribute == "load"
                and _keyword(call, "allow_pickle") is not False
            ):
                offenders.append(f"{line}: pass allow_pickle=False")
            if module == "yaml" and attribute in {"load", "unsafe_load", "full_load"}:
                offenders.append(f"{line}: use yaml.safe_load")
    assert offenders == []


class _Code:
    """Unpickles into a code object: the payload of a pickle that runs code when loaded."""

    def __reduce__(self):
        return (compile, ("open('/tmp/gce-pwned', 'w')", "<pickle>", "exec"))


def test_a_pickle_carrying_a_code_object_is_refused(tmp_path: Path) -> None:
    data = pickle.dumps({"class_ids": [1], "hook": _Code()})
    assert isinstance(pickle.loads(data)["hook"], types.CodeType)  # what a plain load builds
    path = tmp_path / "labels.pkl"
    path.write_bytes(data)
    with pytest.raises(
        RefusedPickleError, match=r"labels\.pkl: refused to unpickle 'builtins.compile'"
    ):
        safe_pickle.load(path)
