"""Reading and writing the files inside stage artifacts: versioned JSON headers, reports.

Every artifact format of gce (stage-2 regressor, semantic prototypes, ...) is a directory with
a JSON header naming its ``format`` and ``version`` beside its tensor files; reports are the
same table written as Markdown, CSV and JSON. Loading checks, in order: the files exist
(:class:`~gce.errors.DataError` otherwise), the header parses (``DataError``), the format name
and the version are the ones this gce reads (:class:`~gce.errors.UserError`).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

from gce.errors import DataError, UserError


def read_header(
    header_path: Path,
    required: Sequence[Path],
    format_name: str,
    version: int,
    what: str,
    rerun: str,
) -> dict[str, Any]:
    """Check an artifact's files and return its validated JSON header.

    Args:
        header_path: The JSON header file.
        required: Files that must exist besides the header.
        format_name: The header's expected ``format``.
        version: The ``version`` this gce reads.
        what: The artifact's name in messages (e.g. ``"stage-2 regressor artifact"``).
        rerun: The command that rebuilds the artifact, for messages.

    Raises:
        DataError: A file is missing or the header is not JSON.
        UserError: Another format or an unknown version.
    """
    for path in (header_path, *required):
        if not path.is_file():
            raise DataError(
                f"{path}: missing; {path.parent} is not a complete {what}. Rerun `{rerun}`."
            )
    try:
        header = json.loads(header_path.read_text())
    except json.JSONDecodeError as error:
        raise DataError(f"{header_path}: not valid JSON ({error}); rerun `{rerun}`.") from error
    found = header.get("format") if isinstance(header, dict) else header
    if not isinstance(header, dict) or found != format_name:
        raise UserError(
            f"{header_path}: not a {what} (format {found!r}, expected {format_name!r})."
        )
    if header.get("version") != version:
        raise UserError(
            f"{header_path}: {what} format version {header.get('version')!r}; this gce reads "
            f"version {version}. Rerun `{rerun}`."
        )
    return header


class Report(Protocol):
    """A table that renders itself as Markdown, CSV and JSON."""

    def to_markdown(self) -> str:
        """The Markdown table."""
        ...

    def to_csv(self) -> str:
        """The CSV table."""
        ...

    def to_json(self) -> str:
        """The JSON document."""
        ...


def write_report_files(report: Report, directory: Path | str, stem: str) -> dict[str, Path]:
    """Write ``<stem>.md``, ``<stem>.csv`` and ``<stem>.json``; return the paths by format."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = {
        "markdown": directory / f"{stem}.md",
        "csv": directory / f"{stem}.csv",
        "json": directory / f"{stem}.json",
    }
    paths["markdown"].write_text(report.to_markdown())
    paths["csv"].write_text(report.to_csv())
    paths["json"].write_text(report.to_json())
    return paths
