"""The shape of an input error at the command line: exit 2, one message, no traceback."""

from __future__ import annotations

from collections.abc import Iterable

import pytest

from gce.cli import main


def assert_input_error(
    capsys: pytest.CaptureFixture[str], argv: list[str], expected: Iterable[str]
) -> str:
    """Run ``gce argv``; assert exit 2, one ``error:`` line holding every ``expected`` text.

    Returns:
        The message from its ``error:`` on.
    """
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.count("error: ") == 1
    message = err[err.index("error: ") :]
    for text in expected:
        assert text in message, f"{text!r} not in {message!r}"
    return message
