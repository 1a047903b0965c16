"""docs/robustness.md is the index of the robustness suite: every test id it names is collected
by pytest, and every test in tests/robustness/ is named there (in its class's section).

Ids are written in full (`` `tests/x.py::test_y` ``, parametrised ones with ``[case]``), or as
`` `[case]` `` in a table preceded by ``<!-- cases: tests/x.py::test_y -->``. A parametrised
test named without a case stands for all its cases.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "robustness.md"
SUITE = "tests/robustness"

_FULL = re.compile(r"`(tests/[\w/.-]+\.py::[^`\s]+)`")
_CASE = re.compile(r"`\[([^`\]]+)\]`")
_BASE = re.compile(r"<!-- cases: (tests/\S+\.py::\S+) -->")


def listed_ids(text: str) -> set[str]:
    """Every test id the page names, with ``[case]`` shorthands expanded."""
    ids: set[str] = set()
    base: str | None = None
    for line in text.splitlines():
        match = _BASE.search(line)
        if match:
            base = match.group(1)
            continue
        if not line.strip():
            base = None  # a table ends at a blank line
        ids.update(_FULL.findall(line))
        if base is not None:
            ids.update(f"{base}[{case}]" for case in _CASE.findall(line))
    return ids


class _Collector:
    """A pytest plugin that keeps the node ids of the collected items."""

    def __init__(self) -> None:
        self.ids: set[str] = set()

    def pytest_collection_modifyitems(self, items: list[pytest.Item]) -> None:
        self.ids.update(item.nodeid for item in items)


def collected_ids(paths: list[str]) -> set[str]:
    collector = _Collector()
    args = ["--collect-only", "-q", "-p", "no:cacheprovider", f"--rootdir={ROOT}", *paths]
    code = pytest.main([str(ROOT / a) if a.startswith("tests") else a for a in args], [collector])
    assert code == 0, f"collecting {paths} failed with exit code {code}"
    return collector.ids


def _covered(node: str, listed: set[str]) -> bool:
    return node in listed or node.split("[", 1)[0] in listed


def test_the_index_names_only_collected_tests_and_every_robustness_test(
    capsys: pytest.CaptureFixture[str],
) -> None:
    listed = listed_ids(DOC.read_text())
    assert any(i.startswith(f"{SUITE}/test_input_errors.py") for i in listed)
    files = sorted({i.split("::", 1)[0] for i in listed} | {SUITE})
    collected = collected_ids(files)
    capsys.readouterr()  # the nested session's collection listing
    suite = {i for i in collected if i.startswith(f"{SUITE}/")}
    assert len(suite) > 100, sorted(suite)[:5]
    stale = sorted(i for i in listed if i not in collected and not _is_base(i, collected))
    assert not stale, f"docs/robustness.md names tests pytest does not collect: {stale}"
    missing = sorted(i for i in suite if not _covered(i, listed))
    assert not missing, f"tests in {SUITE} that docs/robustness.md does not list: {missing}"


def _is_base(test_id: str, collected: set[str]) -> bool:
    return "[" not in test_id and any(c.startswith(f"{test_id}[") for c in collected)


def test_the_shorthand_expands_within_its_table_only() -> None:
    text = (
        "<!-- cases: tests/a.py::test_x -->\n| a | `[one]` |\n| b | `[two]`, `tests/b.py::t` |\n"
        "\n| c | `[three]` |\n"
    )
    assert listed_ids(text) == {
        "tests/a.py::test_x[one]",
        "tests/a.py::test_x[two]",
        "tests/b.py::t",
    }
