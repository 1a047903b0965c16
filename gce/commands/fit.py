"""``gce fit RECIPE [key=value ...] [--stage NAME] [--force] [--print-config]``.

Runs the recipe's stages in order (paper §3: shape_stage1 -> prototypes -> shape_stage2 ->
pose), skipping every stage whose artifact is already in the store.
"""

from __future__ import annotations

import argparse
import sys

from rich.console import Console

from gce.pipeline import Pipeline
from gce.recipe import load_recipe
from gce.recipe_schema import STAGE_NAMES


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the verb's arguments."""
    parser.add_argument("recipe", help="recipe YAML file (e.g. recipes/synthcat.yaml)")
    parser.add_argument("overrides", nargs="*", help="dotted key=value overrides")
    parser.add_argument(
        "--stage",
        action="append",
        choices=STAGE_NAMES,
        default=[],
        help="run only this stage (repeatable); its inputs must already be in the store",
    )
    parser.add_argument("--force", action="store_true", help="rerun stages whose artifact exists")
    parser.add_argument(
        "--print-config", action="store_true", help="print the resolved recipe and exit"
    )


def run(args: argparse.Namespace) -> int:
    """Validate the recipe, then run its stages."""
    loaded = load_recipe(args.recipe, args.overrides)
    if args.print_config:
        sys.stdout.write(loaded.to_yaml())
        return 0
    console = Console(stderr=True, highlight=False, markup=False)
    results = Pipeline(loaded, log=console.print).run(args.stage, args.force)
    for result in results:
        state = "reused" if result.skipped else "trained"
        console.print(f"{result.stage:<13} {state:<8} {result.artifact.path}")
    return 0
