"""``gce plugins [--group G]``: every registered component with its provenance.

A name that two distributions register is listed once per distribution (a recipe picks one
with ``distribution:`` in the component node); a plugin that fails to import or was built
for another plugin API is listed, marked, and explained below the table (exit 2).
"""

from __future__ import annotations

import argparse

from rich.markup import escape
from rich.table import Table

from gce.console import console
from gce.errors import PluginError
from gce.registry import GROUPS, PLUGIN_API_VERSION, get_registry


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the verb's arguments."""
    parser.add_argument("--group", choices=sorted(GROUPS), help="list only this entry-point group")


def run(args: argparse.Namespace) -> int:
    """List plugins as a table; exit 2 when any of them fails to load."""
    registry = get_registry()
    table = Table(title=f"gce plugins (plugin API {PLUGIN_API_VERSION})", show_lines=False)
    for column in ("name", "group", "distribution", "version", "description"):
        table.add_column(column, overflow="fold")
    failures: list[str] = []
    for info in registry.infos(args.group):
        clash = len(registry.providers(info.group, info.name)) > 1
        try:
            description = escape(
                registry.spec(info.group, info.name, info.distribution).description
            )
        except PluginError as error:
            failures.append(str(error))
            description = "[red]not loadable (see below)[/red]"
        if clash:
            description += (
                f" [yellow](name also registered by another distribution: recipes choose "
                f"with distribution: {info.distribution})[/yellow]"
            )
        table.add_row(info.name, info.group, info.distribution, info.version, description)
    console(highlight=False).print(table)
    if failures:
        raise PluginError("\n".join(failures))
    return 0
