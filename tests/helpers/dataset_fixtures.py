"""Session fixtures: the tiny HouseCat6D and NOCS datasets written by ``dataset_writers/``."""

from __future__ import annotations

from pathlib import Path

import pytest

from helpers.dataset_writers.housecat6d import write_housecat6d
from helpers.dataset_writers.nocs import write_nocs


@pytest.fixture(scope="session")
def housecat(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("hc6d_fixture")
    return root, write_housecat6d(root)


@pytest.fixture(scope="session")
def nocs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("nocs_fixture")
    return root, write_nocs(root)
