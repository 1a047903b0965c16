"""The ``gce evaluate`` verb: score standard result pickles with a protocol.

``gce evaluate RESULTS --protocol nocs|housecat6d [--iou legacy|corrected] [--degrees 5,10]
[--shifts 2,5] [--iou-thresholds 0.1,0.25,0.5,0.75] [--by visibility [--visibility-bins
0,0.3,0.6,1]] [--out DIR]``. RESULTS is a folder searched
recursively for ``*.pkl`` (sorted by path) or one file. Prints a table per IoU variant; with
``--out`` also writes ``metrics.md``, ``metrics.csv``, ``metrics.json`` and the
``curve_{iou,rotation,translation}.png`` plots. When several IoU variants are reported (the
``housecat6d`` default: legacy and corrected) the first uses those names and the others get a
``-<variant>`` suffix (``metrics-corrected.json``, ``curve_iou-corrected.png``).

``--by visibility`` breaks every metric down by the GT's visible fraction (the result entry
``gt_visib_fract``; :mod:`gce.metrics.visibility` states the binning rule): a second table per
variant, ``by_visibility`` in ``metrics.json`` and ``metrics_by_visibility.csv``. Results
without that entry still evaluate, and the breakdown says the data is absent.
"""

from __future__ import annotations

import argparse
import contextlib
import warnings

from rich.console import Console

from gce.commands.outputs import output_folder
from gce.console import console as make_console
from gce.errors import UserError
from gce.metrics.protocols import PROTOCOLS


def _numbers(text: str) -> list[float]:
    try:
        values = [float(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers such as 5,10, got {text!r}"
        ) from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one number")
    return values


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``gce evaluate`` arguments to ``parser``."""
    parser.add_argument("results", help="folder of per-image result pickles (recursive) or a .pkl")
    parser.add_argument(
        "--protocol", required=True, choices=sorted(PROTOCOLS), help="evaluation protocol"
    )
    parser.add_argument(
        "--iou",
        choices=("legacy", "corrected"),
        default=None,
        help="3D IoU variant (also used for the IoU-0.1 pose pre-filter); legacy is what "
        "published numbers use. Default: legacy for nocs, both for housecat6d",
    )
    parser.add_argument("--degrees", type=_numbers, help="rotation thresholds, e.g. 5,10")
    parser.add_argument("--shifts", type=_numbers, help="translation thresholds in cm, e.g. 2,5")
    parser.add_argument(
        "--iou-thresholds", type=_numbers, help="3D IoU thresholds, e.g. 0.1,0.25,0.5,0.75"
    )
    parser.add_argument(
        "--by",
        choices=("visibility",),
        default=None,
        help="break every metric down by the GT's visible fraction (result entry "
        "gt_visib_fract; COCO area-range rule, see docs/evaluation.md)",
    )
    parser.add_argument(
        "--visibility-bins",
        type=_numbers,
        default=None,
        help="bin edges of --by visibility (default 0,0.3,0.6,1: [0,0.3) [0.3,0.6) [0.6,1])",
    )
    parser.add_argument("--out", help="folder for metrics.md / .csv / .json and the AP curve plots")
    parser.add_argument(
        "--force",
        action="store_true",
        help="write into a non-empty --out folder another verb or you filled",
    )


def run(args: argparse.Namespace) -> int:
    """Run ``gce evaluate``; returns the exit code (user mistakes raise ``UserError``)."""
    console = make_console()  # logs and pipes: tables keep their width
    errors = make_console(stderr=True, soft_wrap=True)  # a wrapped file path cannot be copied
    if args.iou_thresholds is not None and any(not 0 <= t <= 1 for t in args.iou_thresholds):
        raise UserError(f"--iou-thresholds must lie in [0, 1], got {args.iou_thresholds}.")
    if getattr(args, "visibility_bins", None) is not None and getattr(args, "by", None) is None:
        raise UserError("--visibility-bins needs --by visibility.")
    with contextlib.ExitStack() as stack:
        if args.out is not None:
            stack.enter_context(output_folder(args.out, "evaluate", args.force))
        return _evaluate(args, console, errors)


def _evaluate(args: argparse.Namespace, console: Console, errors: Console) -> int:
    from gce.metrics.evaluate import evaluate_path
    from gce.metrics.results_io import EvaluationWarning
    from gce.metrics.tables import (
        rich_table,
        rich_visibility_table,
        visibility_note,
        write_tables,
    )
    from gce.metrics.visibility import DEFAULT_BINS

    by = getattr(args, "by", None)
    bins = (getattr(args, "visibility_bins", None) or DEFAULT_BINS) if by == "visibility" else None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", EvaluationWarning)
        results = evaluate_path(
            args.results,
            args.protocol,
            iou=args.iou,
            degrees=args.degrees,
            shifts_cm=args.shifts,
            iou_thresholds=args.iou_thresholds,
            curves=args.out is not None,
            visibility_bins=bins,
        )
    for warning in caught:
        if issubclass(warning.category, EvaluationWarning):
            errors.print(f"[yellow]warning:[/yellow] {warning.message}", highlight=False)
        else:
            warnings.warn_explicit(
                warning.message, warning.category, warning.filename, warning.lineno
            )
    for index, result in enumerate(results):
        console.print(rich_table(result))
        if result.visibility is not None:
            table = rich_visibility_table(result)
            if table is None:
                console.print(visibility_note(result), highlight=False)
            else:
                console.print(table)
        if args.out is not None:
            from gce.metrics.curves import plot_curves

            suffix = "" if index == 0 else f"-{result.iou_variant}"
            paths = write_tables(result, args.out, suffix) + plot_curves(result, args.out, suffix)
            console.print("wrote " + ", ".join(str(p) for p in paths), highlight=False)
    return 0
