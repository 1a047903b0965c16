"""Tables written to a file or a pipe keep their width (rich would fold them at 80 columns)."""

from __future__ import annotations

import pytest

from gce.cli import main
from gce.console import UNCUT_WIDTH, console


def test_a_pipe_gets_an_uncut_console(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("COLUMNS", raising=False)
    assert console().width == UNCUT_WIDTH
    monkeypatch.setenv("COLUMNS", "132")
    assert console().width == 132


def test_plugins_table_rows_are_not_folded(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("COLUMNS", raising=False)
    assert main(["plugins", "--group", "gce.priors"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if "instance_semantic" in line]
    assert len(rows) == 1 and "the full method (row 4)" in rows[0] and len(rows[0]) > 80
