"""``gce plugins [--group G]``: every registered component with its provenance."""

from __future__ import annotations

import argparse

from rich.console import Console
from rich.table import Table

from gce.errors import PluginError
from gce.registry import GROUPS, get_registry


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the verb's arguments."""
    parser.add_argument("--group", choices=sorted(GROUPS), help="list only this entry-point group")


def _description(cls: type) -> str:
    doc = (cls.__doc__ or "").strip()
    return doc.splitlines()[0] if doc else ""


def run(args: argparse.Namespace) -> int:
    """List plugins as a table; exit 2 when any of them fails to import."""
    registry = get_registry()
    table = Table(title="gce plugins", show_lines=False)
    for column in ("name", "group", "distribution", "version", "description"):
        table.add_column(column, overflow="fold")
    failures: list[str] = []
    for info in registry.infos(args.group):
        try:
            description = _description(registry.get(info.group, info.name))
        except PluginError as error:
            failures.append(str(error))
            description = "[red]failed to import (see below)[/red]"
        table.add_row(info.name, info.group, info.distribution, info.version, description)
    console = Console(width=max(Console().width, 120))
    console.print(table)
    if failures:
        raise PluginError("\n".join(failures))
    return 0
