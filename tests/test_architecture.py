"""The package layers of docs/architecture.md hold in the code: no import points upwards.

The allowed direction is read from the table in the doc itself, so the doc and the test cannot
drift apart; every import of a ``gce`` module counts, lazy imports inside functions included.
"""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "gce"
DOC = REPO / "docs" / "architecture.md"


def read_layers() -> dict[str, int]:
    """``{top-level name: layer}`` from the doc's layer table."""
    text = DOC.read_text(encoding="utf-8")
    table = text.split("<!-- layers:", 1)[1]
    layers: dict[str, int] = {}
    for line in table.splitlines()[1:]:
        if not line.startswith("|"):
            if layers:
                break
            continue
        cells = [cell.strip() for cell in line.strip("|").split("|")]
        if not cells[0].isdigit():
            continue
        for name in re.findall(r"`([^`]+)`", cells[1]):
            layers[name] = int(cells[0])
    return layers


def top_level(module: str) -> str:
    """``gce.pipeline.store`` -> ``pipeline``; ``gce`` itself -> ``__init__``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imported_modules(path: Path) -> list[tuple[int, str]]:
    """Every ``gce`` module ``path`` imports, with its line (``from gce import x`` -> ``gce.x``)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names if a.name.split(".")[0] == "gce"]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module == "gce":
                found += [(node.lineno, f"gce.{a.name}") for a in node.names]
            elif node.module.startswith("gce."):
                found.append((node.lineno, node.module))
    return found


def test_every_top_level_name_has_a_layer() -> None:
    layers = read_layers()
    names = {p.stem for p in PACKAGE.glob("*.py")} | {
        p.parent.name for p in PACKAGE.glob("*/__init__.py")
    }
    assert names - set(layers) == set(), "add these to the layer table of docs/architecture.md"
    assert set(layers) - names == set(), "the layer table names modules that do not exist"


def test_no_import_points_to_a_higher_layer() -> None:
    layers = read_layers()
    violations = []
    for path in sorted(PACKAGE.rglob("*.py")):
        source = top_level(module_name(path))
        for line, target in imported_modules(path):
            name = top_level(target)
            if name == "__version__":  # ``from gce import __version__``: the package's own
                continue
            if name in layers and layers[name] > layers[source]:
                violations.append(
                    f"{path.relative_to(REPO)}:{line} ({source}, layer {layers[source]}) imports "
                    f"{target} (layer {layers[name]})"
                )
    assert violations == []


def test_the_checker_sees_an_upward_import(tmp_path: Path) -> None:
    fake = tmp_path / "gce" / "metrics" / "bad.py"
    fake.parent.mkdir(parents=True)
    fake.write_text("def f():\n    from gce.pipeline.runner import run\n")
    assert imported_modules(fake) == [(2, "gce.pipeline.runner")]
    layers = read_layers()
    assert layers[top_level("gce.pipeline.runner")] > layers["metrics"]


def test_top_level_holds_only_entry_points_leaves_and_facades() -> None:
    modules = sorted(p.name for p in PACKAGE.glob("*.py"))
    assert modules == [
        "__init__.py",
        "__main__.py",
        "categories.py",
        "cli.py",
        "console.py",
        "devices.py",
        "errors.py",
        "registry.py",
        "safe_pickle.py",
        "testing.py",
        "write_errors.py",
    ]


@pytest.mark.parametrize("module", ["gce.config.recipe", "gce.cli"])
def test_recipe_parsing_imports_neither_torch_nor_lightning(module: str) -> None:
    code = f"import sys, {module}; print(sorted({{'torch', 'lightning'}} & set(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize(
    "argv",
    [
        ["config", "recipes/synthcat.yaml"],
        ["config", "recipes/housecat.yaml"],
        ["config", "recipes/real275.yaml"],
        ["config", "recipes/agpose_housecat.yaml"],
        ["plugins"],
    ],
)
def test_light_verbs_import_neither_torch_nor_lightning(argv: list[str]) -> None:
    """Validating every shipped recipe and listing plugins reads only torch-free specs."""
    code = (
        "import sys, contextlib, io\n"
        "from gce.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        f"    code = main({argv!r})\n"
        "print(code, sorted({'torch', 'lightning'} & set(sys.modules)))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO
    )
    assert out.stdout.strip().splitlines()[-1] == "0 []", out.stderr
