"""``gce sweep RECIPE key=a,b other=x,y [--seeds 0,1] [--jobs N] [--name NAME]``.

Validates every grid point, then runs each as its own ``gce fit`` process
(:mod:`gce.experiments.sweep`), skipping points whose artifact exists, and prints a summary
table. Exit code 1 when a point failed (the others still ran), 2 for a user error found before
launching.
"""

from __future__ import annotations

import argparse
import sys

from rich.console import Console
from rich.table import Table

from gce.experiments.sweep import Sweep, parse_seeds


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the verb's arguments."""
    parser.add_argument("recipe", help="recipe YAML file (e.g. recipes/synthcat.yaml)")
    parser.add_argument(
        "grid",
        nargs="*",
        help="key=value (every point) or key=a,b,... (a grid axis; Hydra-style comma list)",
    )
    parser.add_argument(
        "--seeds", help="comma-separated seeds; each sets --seed-keys (e.g. --seeds 0,1,2)"
    )
    parser.add_argument(
        "--seed-keys",
        help="keys a seed sets, comma-separated (default: seed and <last stage>.seed, "
        "i.e. seed,pose.seed)",
    )
    parser.add_argument("--jobs", type=int, default=1, help="grid points running at once")
    parser.add_argument(
        "--name", help="sweep name (default: recipe name + grid hash); folder <runs>/sweeps/NAME"
    )
    parser.add_argument(
        "--dry-run",
        action="store_true",
        help="validate every point and list them with their recorded status; run nothing",
    )


def run(args: argparse.Namespace) -> int:
    """Validate the grid, run the points that are not done, print the summary."""
    console = Console(stderr=True, highlight=False)
    seed_keys = args.seed_keys.split(",") if args.seed_keys else None
    sweep = Sweep(
        args.recipe,
        args.grid,
        parse_seeds(args.seeds),
        args.name,
        seed_keys,
        lambda line: console.print(line, markup=False),
    )
    if args.dry_run:
        console.print(summary(sweep))
        console.print(f"{len(sweep.points)} points validate; statuses are as last recorded.")
        return 0
    try:
        failed = sweep.run(jobs=args.jobs)
    finally:
        console.print(summary(sweep))
    sys.stdout.write(f"{sweep.directory}\n")
    if failed:
        console.print(
            f"[bold red]{failed} of {len(sweep.points)} points failed[/]; their logs are in "
            f"{sweep.directory / 'logs'}. Fix the cause and rerun the same command: finished "
            "points are skipped."
        )
        return 1
    console.print(
        f"all {len(sweep.points)} points done. Compare them: gce compare {sweep.directory}"
    )
    return 0


def summary(sweep: Sweep) -> Table:
    """The per-point status table."""
    table = Table(title=f"sweep {sweep.name} ({sweep.directory})", title_justify="left")
    for column in ("point", "status", "exit", "wall s", f"{sweep.final_stage} artifact"):
        table.add_column(column, justify="right" if column in ("exit", "wall s") else "left")
    colours = {"done": "green", "failed": "red", "running": "yellow", "pending": "dim"}
    for point in sweep.points:
        entry = sweep.entry(point)
        status = entry["status"]
        artifact = entry.get("artifacts", {}).get(sweep.final_stage, {}).get("hash", "")
        wall = entry.get("wall_s")
        grid = [o for o in point.overrides if o.partition("=")[0] not in sweep.seed_keys]
        seed = [] if point.seed is None else [f"seed={point.seed}"]
        table.add_row(
            " ".join([*grid, *seed]) or "base",
            f"[{colours.get(status, 'white')}]{status}[/]",
            "" if entry.get("returncode") is None else str(entry["returncode"]),
            "" if wall is None else f"{wall:.1f}",
            artifact,
        )
    return table
