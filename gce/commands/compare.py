"""``gce compare RUNS... | SWEEP_DIR [--out DIR] [--metrics 5deg2cm,10deg5cm,...]``.

Prints one table of the runs' test metrics, per category and mean ± std over seeds
(:mod:`gce.experiments.compare`), and with ``--out`` writes it as Markdown and CSV. It reads
only the run and artifact files, so the result does not depend on the wandb mode.
"""

from __future__ import annotations

import argparse
import contextlib

from gce.console import console as make_console
from gce.experiments.compare import compare, find_runs, rich_tables, write_comparison


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the verb's arguments."""
    parser.add_argument(
        "runs",
        nargs="+",
        help="pose artifact dirs, run dirs, a sweep dir (<runs>/sweeps/NAME) or a folder to search",
    )
    parser.add_argument("--out", help="write compare.md, compare.csv, compare_runs.csv here")
    parser.add_argument(
        "--force",
        action="store_true",
        help="write into a non-empty --out folder another verb or you filled",
    )
    parser.add_argument(
        "--metrics",
        help="comma-separated columns (default: IoU25,IoU50,IoU75,5deg2cm,5deg5cm,10deg2cm,"
        "10deg5cm where present)",
    )


def run(args: argparse.Namespace) -> int:
    """Collect the runs, aggregate over seeds, print and write the table."""
    from gce.commands.outputs import output_folder

    metrics = [m for m in args.metrics.split(",") if m] if args.metrics else None
    with contextlib.ExitStack() as stack:
        out = None
        if args.out:
            out = stack.enter_context(output_folder(args.out, "compare", args.force))
        comparison = compare(find_runs(args.runs), metrics)
        console = make_console(highlight=False)
        for table in rich_tables(comparison):
            console.print(table)
        written = write_comparison(comparison, out) if out is not None else []
    for path in written:
        make_console(stderr=True, highlight=False).print(f"wrote {path}")
    return 0
