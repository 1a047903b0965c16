"""``gce bench [--config paper|demo|RECIPE] [--device cpu|cuda] [--out FILE.json]``.

Measures the machine's matmul limit, pose inference (batch 1 and 8, with and without the image
encoder), training steps (batch 8 and 36), stage-2 reconstruction, the DataModule (0 and 2
workers), ``gce evaluate`` on 2,750 images, FLOPs per object and peak RSS (:mod:`gce.bench`),
prints a table with the performance targets of docs/performance.md and writes the JSON (default
``docs/benchmarks/bench-<config>-<device>-<date>.json``).
"""

from __future__ import annotations

import argparse
import datetime
from pathlib import Path

from rich.console import Console

from gce.errors import UserError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the verb's arguments."""
    from gce.bench.runner import MEASURES

    parser.add_argument(
        "--config",
        default="paper",
        help="paper (recipes/housecat.yaml), demo (recipes/synthcat.yaml) or a recipe file",
    )
    parser.add_argument(
        "overrides",
        nargs="*",
        metavar="key=value",
        help="recipe overrides as gce fit takes them (pose.network.activation_checkpointing=false)",
    )
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    parser.add_argument("--out", help="JSON file (default docs/benchmarks/bench-...-DATE.json)")
    parser.add_argument("--force", action="store_true", help="replace --out if it exists")
    parser.add_argument("--repeat", type=int, default=2, help="timed runs per measure (median)")
    parser.add_argument(
        "--measures",
        default=",".join(MEASURES),
        help=f"comma-separated subset of {','.join(MEASURES)}",
    )
    parser.add_argument("--data-root", help="dataset for the loader (default: generate SynthCat)")
    parser.add_argument("--images", type=int, default=2750, help="images of the evaluate measure")
    parser.add_argument(
        "--profile", action="store_true", help="also profile a training step and the loader"
    )
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    parser.add_argument(
        "--clock",
        choices=("wall", "cpu"),
        default="wall",
        help="clock of the rates: wall, or this process's CPU time (a shared, loaded machine)",
    )
    parser.add_argument(
        "--in-process",
        action="store_true",
        help="run every measure in this process (faster; peak RSS is then an upper bound)",
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="smoke-test sizes (1 run, small GEMMs, tiny dataset, 100 images); targets not judged",
    )


def run(args: argparse.Namespace) -> int:
    """Run the benchmark, print the tables, write the JSON."""
    from gce.bench.report import print_report, write_report
    from gce.bench.runner import MEASURES, BenchOptions, run_bench

    measures = tuple(m.strip() for m in args.measures.split(",") if m.strip())
    unknown = sorted(set(measures) - set(MEASURES))
    if unknown:
        raise UserError(
            f"--measures: unknown {', '.join(unknown)}; choose from {', '.join(MEASURES)}."
        )
    if args.repeat < 1 or args.images < 1:
        raise UserError("--repeat and --images must be at least 1.")
    if args.data_root is not None and not Path(args.data_root).is_dir():
        raise UserError(
            f"--data-root {args.data_root}: no such folder. Pass a dataset in the HouseCat6D "
            "layout, or leave the option out to generate a SynthCat."
        )
    if args.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise UserError(
                "--device cuda: this torch build sees no CUDA GPU. Run on a GPU machine with a "
                "CUDA build of torch, or use --device cpu."
            )
    options = BenchOptions(
        config=args.config,
        device=args.device,
        repeat=args.repeat,
        quick=args.quick,
        isolate=not args.in_process,
        data_root=args.data_root,
        images=args.images,
        measures=measures,
        profile=args.profile,
        threads=args.threads,
        clock=args.clock,
        overrides=tuple(args.overrides),
    )
    log = Console(stderr=True, highlight=False, markup=False)
    name = Path(args.config).stem if args.config.endswith((".yaml", ".yml")) else args.config
    out = args.out or (
        Path("docs/benchmarks") / f"bench-{name}-{args.device}-{datetime.date.today()}.json"
    )
    from gce.commands.outputs import claim_file

    claim_file(out, args.force)
    report = run_bench(options, log=log.print, checkpoint=lambda part: write_report(part, out))
    print_report(report, Console(highlight=False, width=200))
    log.print(f"wrote {write_report(report, out)}")
    return 1 if failed_sections(report) else 0


def failed_sections(report: dict) -> list[str]:
    """Sections of the report holding a failed measure."""
    failed = []
    for section, value in report.items():
        rows = value if isinstance(value, list) else [value]
        if any(isinstance(row, dict) and "error" in row for row in rows):
            failed.append(section)
    return failed
