"""``gce compare RUNS... | SWEEP_DIR [--out DIR] [--metrics 5deg2cm,10deg5cm,...] [--ci]``.

Prints one table of the runs' test metrics, per category and mean ± std over seeds
(:mod:`gce.experiments.compare`), and with ``--out`` writes it as Markdown and CSV. It reads
only the run and artifact files, so the result does not depend on the wandb mode.

``--ci`` adds, for every row against the baseline row (``--baseline``, default the first), a
paired scene-clustered bootstrap interval of the mAP difference, overall and per visibility
bin, with the paired seeds' t interval beside it (:mod:`gce.experiments.bootstrap`;
``compare_ci.md`` / ``compare_ci.json`` with ``--out``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
from pathlib import Path

from gce.console import console as make_console
from gce.errors import UserError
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
    parser.add_argument(
        "--ci",
        action="store_true",
        help="paired bootstrap interval of each row's difference to the baseline row "
        "(resamples test scenes; needs the runs' results/ folders)",
    )
    parser.add_argument("--baseline", help="row label the others are compared with (default first)")
    parser.add_argument(
        "--resamples", type=int, default=1000, help="bootstrap resamples of --ci (default 1000)"
    )
    parser.add_argument(
        "--ci-level", type=float, default=0.95, help="confidence level of --ci (default 0.95)"
    )
    parser.add_argument("--ci-seed", type=int, default=0, help="seed of the resampling (default 0)")


def run(args: argparse.Namespace) -> int:
    """Collect the runs, aggregate over seeds, print and write the table."""
    from gce.commands.outputs import output_folder

    metrics = [m for m in args.metrics.split(",") if m] if args.metrics else None
    if args.baseline and not getattr(args, "ci", False):
        raise UserError("--baseline needs --ci.")
    with contextlib.ExitStack() as stack:
        out = None
        if args.out:
            out = stack.enter_context(output_folder(args.out, "compare", args.force))
        comparison = compare(find_runs(args.runs), metrics)
        console = make_console(highlight=False)
        for table in rich_tables(comparison):
            console.print(table)
        written = write_comparison(comparison, out) if out is not None else []
        if getattr(args, "ci", False):
            from gce.experiments.bootstrap import (
                bootstrap_comparison,
                ci_markdown,
                rich_ci_tables,
            )

            intervals = bootstrap_comparison(
                comparison,
                args.baseline,
                resamples=args.resamples,
                level=args.ci_level,
                seed=args.ci_seed,
            )
            for table in rich_ci_tables(intervals, comparison.metrics):
                console.print(table)
            if out is not None:
                folder = Path(out)
                (folder / "compare_ci.md").write_text(
                    ci_markdown(intervals, comparison.metrics), encoding="utf-8"
                )
                document = [r.to_json() for r in intervals]
                (folder / "compare_ci.json").write_text(
                    json.dumps(document, indent=2, allow_nan=False) + "\n", encoding="utf-8"
                )
                written += [folder / "compare_ci.md", folder / "compare_ci.json"]
    for path in written:
        make_console(stderr=True, highlight=False).print(f"wrote {path}")
    return 0
