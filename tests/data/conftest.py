"""Session fixtures: the tiny HouseCat6D and NOCS datasets written by ``fixtures/``."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

_FIXTURES = Path(__file__).parent / "fixtures"
_NAME = "gce_test_data_fixtures"
if _NAME not in sys.modules:
    _spec = importlib.util.spec_from_file_location(
        _NAME, _FIXTURES / "__init__.py", submodule_search_locations=[str(_FIXTURES)]
    )
    _module = importlib.util.module_from_spec(_spec)
    sys.modules[_NAME] = _module
    _spec.loader.exec_module(_module)

from gce_test_data_fixtures.housecat6d import write_housecat6d  # noqa: E402


@pytest.fixture(scope="session")
def housecat(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("hc6d_fixture")
    return root, write_housecat6d(root)


@pytest.fixture(scope="session")
def nocs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    from gce_test_data_fixtures.nocs import write_nocs

    root = tmp_path_factory.mktemp("nocs_fixture")
    return root, write_nocs(root)
