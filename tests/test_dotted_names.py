"""Every dotted name that points at gce's code resolves (docs/architecture.md).

Entry points, the CLI's verb table, the pipeline's stage table and the shape-bank module an
exported model restores from name modules by string; a package move that forgets one fails here
rather than at a user's first run.
"""

from __future__ import annotations

import importlib
from pathlib import Path

import pytest
import tomllib

from gce import cli
from gce.delivery.export import ShapeBankProvider
from gce.pipeline.runner import STAGES
from gce.registry import PluginSpec

REPO = Path(__file__).resolve().parents[1]


def resolve(target: str) -> object:
    """``module:attr`` or ``module`` -> the object."""
    module, _, attr = target.partition(":")
    obj: object = importlib.import_module(module)
    for part in filter(None, attr.split(".")):
        obj = getattr(obj, part)
    return obj


def entry_points() -> list[tuple[str, str]]:
    project = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    found = [(f"scripts.{name}", value) for name, value in project["scripts"].items()]
    for group, entries in project["entry-points"].items():
        found += [(f"{group}.{name}", value) for name, value in entries.items()]
    return found


@pytest.mark.parametrize(("name", "target"), entry_points(), ids=[n for n, _ in entry_points()])
def test_pyproject_entry_point_resolves(name: str, target: str) -> None:
    found = resolve(target)
    assert found is not None
    if isinstance(found, PluginSpec):  # a declaration: its implementation uses its config
        assert found.load().Config is found.config


def verbs() -> list[tuple[str, cli.Verb]]:
    found = list(cli.VERBS.items())
    for group, (_, table) in cli.SUBVERBS.items():
        found += [(f"{group} {name}", verb) for name, verb in table.items()]
    return found


@pytest.mark.parametrize(("name", "verb"), verbs(), ids=[n for n, _ in verbs()])
def test_cli_verb_resolves(name: str, verb: cli.Verb) -> None:
    module = importlib.import_module(verb.module)
    assert callable(getattr(module, verb.add)) and callable(getattr(module, verb.run))


@pytest.mark.parametrize("stage", sorted(STAGES))
def test_pipeline_stage_resolves(stage: str) -> None:
    assert isinstance(resolve(STAGES[stage]), type)


def test_export_shape_bank_module_provides_its_functions() -> None:
    module = importlib.import_module(ShapeBankProvider.module)
    assert callable(module.bank_state) and callable(module.bank_from_state)
