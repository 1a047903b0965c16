"""``gce prototypes RECIPE [key=value ...] [--force]``: build the semantic prototypes c_sem.

Runs the recipe's stages up to and including ``prototypes`` (paper §3.2: ``shape_stage1``
-> ``prototypes``), reusing finished artifacts; ``--force`` reruns the prototypes stage only.
"""

from __future__ import annotations

import argparse

from gce.config.recipe import load_recipe
from gce.config.recipe_schema import STAGE_NAMES
from gce.console import console as make_console
from gce.errors import RecipeError
from gce.pipeline.runner import Pipeline

STAGE = "prototypes"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the verb's arguments."""
    parser.add_argument("recipe", help="recipe YAML file (e.g. recipes/synthcat.yaml)")
    parser.add_argument("overrides", nargs="*", help="dotted key=value overrides")
    parser.add_argument(
        "--force", action="store_true", help="rebuild the prototypes even if their artifact exists"
    )


def run(args: argparse.Namespace) -> int:
    """Validate the recipe, run the stages before ``prototypes`` if needed, then it."""
    loaded = load_recipe(args.recipe, args.overrides)
    stages = list(loaded.recipe.stages)
    if STAGE not in stages:
        raise RecipeError(
            f"{args.recipe}: the recipe's stages ({', '.join(stages)}) do not include "
            f"'{STAGE}'. Add it to 'stages:' (after shape_stage1)."
        )
    before = [s for s in STAGE_NAMES[: STAGE_NAMES.index(STAGE)] if s in stages]
    # markup off: the pipeline's "[stage]" prefixes are text, not rich tags
    console = make_console(stderr=True, highlight=False, markup=False, soft_wrap=True)
    pipeline = Pipeline(loaded, log=console.print)
    results = pipeline.run(before, force=False) if before else []
    results += pipeline.run([STAGE], force=args.force)
    for result in results:
        state = "reused" if result.skipped else "built"
        console.print(f"{result.stage:<13} {state:<8} {result.artifact.path}")
    return 0
