"""Rich consoles that fit where the output goes: the terminal's width, or uncut in files.

Rich falls back to 80 columns when stdout is a file or a pipe, which folds every table a user
redirects (``gce plugins > plugins.txt``, ``gce evaluate ... | tee``). :func:`console` keeps
the terminal's width on a terminal and, elsewhere, a width no table of gce reaches (unless
``COLUMNS`` says otherwise).
"""

from __future__ import annotations

import os
from typing import Any

from rich.console import Console

UNCUT_WIDTH = 1000
"""Console width when writing to a file or a pipe: tables keep their natural width."""


def console(stderr: bool = False, **options: Any) -> Console:
    """A :class:`rich.console.Console` on stdout (or stderr) that does not cut tables.

    Args:
        stderr: Write to stderr.
        **options: Further :class:`~rich.console.Console` options (``highlight``, ...).
    """
    if "width" not in options and not Console(stderr=stderr).is_terminal:
        columns = os.environ.get("COLUMNS", "")
        options["width"] = int(columns) if columns.isdigit() else UNCUT_WIDTH
    return Console(stderr=stderr, **options)
