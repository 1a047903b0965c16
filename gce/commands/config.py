"""``gce config RECIPE [key=value ...]``: validate a recipe and print it fully resolved."""

from __future__ import annotations

import argparse
import sys

from gce.config.recipe import load_recipe, plugin_versions


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the verb's arguments."""
    parser.add_argument("recipe", help="recipe YAML file (e.g. recipes/synthcat.yaml)")
    parser.add_argument("overrides", nargs="*", help="dotted key=value overrides")
    parser.add_argument("--out", help="also write the resolved recipe into this directory")
    parser.add_argument(
        "--force", action="store_true", help="write into a non-empty --out gce did not fill"
    )


def run(args: argparse.Namespace) -> int:
    """Validate the recipe (both phases) and print the resolved YAML."""
    loaded = load_recipe(args.recipe, args.overrides)
    sys.stdout.write(loaded.to_yaml())
    for line in plugin_versions(loaded.recipe, loaded.registry):
        sys.stdout.write(f"# {line}\n")
    if args.out:
        from gce.commands.outputs import output_folder

        with output_folder(args.out, "config", args.force) as out:
            path = loaded.save(out)
        sys.stderr.write(f"wrote {path}\n")
    return 0
