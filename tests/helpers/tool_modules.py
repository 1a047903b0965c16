"""Import a script of ``tools/`` as a module, so its functions can be tested in-process."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

TOOLS = Path(__file__).resolve().parents[2] / "tools"


def load_tool(filename: str) -> ModuleType:
    """The module of ``tools/<filename>`` (its ``main`` is not run)."""
    spec = importlib.util.spec_from_file_location(Path(filename).stem, TOOLS / filename)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
