"""``gce fit RECIPE [key=value ...] [--stage NAME] [--force] [--resume] [--verify] [--no-wait]``.

Runs the recipe's stages in order (paper §3: shape_stage1 -> prototypes -> shape_stage2 ->
pose), skipping every stage whose artifact is already in the store.

SIGINT (Ctrl+C) or SIGTERM (a scheduler's stop) stops the run at once, with no traceback: the
stage's artifact is not written, its run directory keeps ``checkpoints/last.ckpt`` from the
last finished epoch, the message says where and how to continue, and the exit code is 130
(SIGINT) or 143 (SIGTERM). ``--resume`` continues the interrupted stage from that checkpoint
and reaches exactly what an uninterrupted run gives (see docs/robustness.md).

A stage that trains holds the lock of its artifact (:mod:`gce.pipeline.lock`): a second
``gce fit`` of the same stage waits, naming the holder, and then reuses what it finished;
``--no-wait`` makes it fail with exit code 2 instead.
"""

from __future__ import annotations

import argparse
import shlex
import sys

from gce.config.recipe import LoadedRecipe, load_recipe
from gce.config.recipe_schema import STAGE_NAMES
from gce.console import console as make_console
from gce.pipeline.runner import LAST_CHECKPOINT, Pipeline
from gce.tasks.interrupt import Interrupted, stop_on_signals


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
        "--resume",
        action="store_true",
        help="continue an interrupted stage from the last.ckpt of its run directory",
    )
    parser.add_argument(
        "--no-wait",
        action="store_true",
        help="fail (exit 2) instead of waiting when another process trains the same artifact",
    )
    parser.add_argument(
        "--verify",
        action="store_true",
        help="check the sha256 of every file of every reused artifact (sizes are always "
        "checked, contents on an artifact's first reuse)",
    )
    parser.add_argument(
        "--print-config", action="store_true", help="print the resolved recipe and exit"
    )


def run(args: argparse.Namespace) -> int:
    """Validate the recipe, then run its stages; 128 + signal number when interrupted."""
    loaded = load_recipe(args.recipe, args.overrides)
    if args.print_config:
        sys.stdout.write(loaded.to_yaml())
        return 0
    console = make_console(stderr=True, highlight=False, markup=False)
    try:
        with stop_on_signals():
            pipeline = Pipeline(loaded, log=console.print, verify=args.verify)
            results = pipeline.run(
                args.stage, args.force, resume=args.resume, wait=not args.no_wait
            )
    except Interrupted as interrupted:
        sys.stderr.write(f"error: {interrupt_message(interrupted, loaded, args.stage)}\n")
        return interrupted.exit_code
    for result in results:
        state = "reused" if result.skipped else "trained"
        console.print(f"{result.stage:<13} {state:<8} {result.artifact.path}")
    return 0


def interrupt_message(
    interrupted: Interrupted, loaded: LoadedRecipe, stages: list[str] | None = None
) -> str:
    """One paragraph: which signal stopped what, where the checkpoint is, how to resume.

    Args:
        interrupted: The interrupt, tagged by the pipeline and the trainer.
        loaded: The recipe that was running.
        stages: The ``--stage`` options of the run.
    """
    command = shlex.join(
        [
            "gce",
            "fit",
            str(loaded.source),
            *loaded.overrides,
            *(f"--stage={s}" for s in stages or ()),
            "--resume",
        ]
    )
    head = f"interrupted by {interrupted.signal_name}"
    if interrupted.stage is None:
        return f"{head} before any stage started; nothing was written. Rerun `{command}`."
    where = f"{head} during stage '{interrupted.stage}'"
    if interrupted.completed_epochs is not None:
        where += f" ({interrupted.completed_epochs} of {interrupted.max_epochs} epochs done)"
    checkpoint = interrupted.run_dir / LAST_CHECKPOINT if interrupted.run_dir else None
    if checkpoint is not None and checkpoint.is_file():
        saved = (
            f"Its artifact was not written; the last epoch-boundary checkpoint is {checkpoint}. "
            f"`{command}` continues from it"
        )
    elif not interrupted.completed_epochs:
        saved = (
            "Its artifact was not written and no epoch had finished, so there is no "
            f"checkpoint yet. `{command}` starts the stage again"
        )
    else:  # epochs finished but their checkpoint is gone (deleted, or checkpoints were off)
        saved = (
            f"Its artifact was not written and {checkpoint or 'the run directory'} does not "
            f"exist, so the finished epochs cannot be continued. `{command}` starts the stage "
            "again"
        )
    return f"{where}. {saved} (finished stages are reused)."
