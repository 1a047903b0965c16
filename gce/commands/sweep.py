"""``gce sweep RECIPE key=a,b other=x,y [--seeds 0,1] [--jobs N] [--launcher local|slurm]``.

Validates every grid point, then runs each as its own ``gce fit`` process
(:mod:`gce.experiments.sweep`) on this machine, or as a SLURM job through submitit
(``--launcher slurm --launcher-config recipes/launcher/slurm.yaml``,
:mod:`gce.experiments.slurm`), skipping points whose artifact exists, and prints a summary
table. Exit code 1 when a point failed or was interrupted (the others still ran), 2 for a user
error found before launching, 128 + n when signal n stopped the sweep (its running points are
stopped and resume on the next run).
"""

from __future__ import annotations

import argparse
import sys

from rich.table import Table

from gce.console import console as make_console
from gce.errors import UserError
from gce.experiments.sweep import Sweep, parse_seeds
from gce.tasks.interrupt import Interrupted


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
    parser.add_argument(
        "--jobs",
        type=int,
        help="grid points running at once (default 1 locally; the preset's array_parallelism "
        "under --launcher slurm)",
    )
    parser.add_argument(
        "--launcher",
        choices=("local", "slurm"),
        default="local",
        help="local: one gce fit process per point on this machine; slurm: one job per point "
        "through submitit (pip install 'gce[slurm]')",
    )
    parser.add_argument(
        "--launcher-config",
        help="launcher preset YAML with a 'slurm:' section (partition, GPUs, time, array "
        "parallelism), e.g. recipes/launcher/slurm.yaml",
    )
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
    console = make_console(stderr=True, highlight=False)
    seed_keys = args.seed_keys.split(",") if args.seed_keys else None
    sweep = Sweep(
        args.recipe,
        args.grid,
        parse_seeds(args.seeds),
        args.name,
        seed_keys,
        lambda line: console.print(line, markup=False),
    )
    if args.launcher_config and args.launcher != "slurm":
        raise UserError("--launcher-config is a preset of --launcher slurm; add --launcher slurm.")
    launcher = None
    jobs = args.jobs or 1
    if args.launcher == "slurm":
        from gce.experiments.slurm import SubmititLauncher, import_submitit, load_preset

        import_submitit()
        preset = load_preset(args.launcher_config)
        jobs = args.jobs or preset.array_parallelism
    if args.dry_run:
        console.print(summary(sweep))
        console.print(f"{len(sweep.points)} points validate; statuses are as last recorded.")
        return 0
    if args.launcher == "slurm":
        launcher = SubmititLauncher(preset, sweep.directory / "submitit", sweep.name)
    try:
        failed = sweep.run(jobs=jobs, launcher=launcher)
    except Interrupted as stop:
        console.print(summary(sweep))
        console.print(
            f"[bold red]sweep interrupted by {stop.signal_name}[/]; the points that were "
            "running are stopped and recorded as interrupted. Rerun the same command: finished "
            "points are skipped and interrupted ones resume from their last checkpoint."
        )
        return stop.exit_code
    console.print(summary(sweep))
    sys.stdout.write(f"{sweep.directory}\n")
    if failed:
        console.print(
            f"[bold red]{failed} of {len(sweep.points)} points failed or were interrupted[/]; "
            f"their logs are in {sweep.directory / 'logs'}. Fix the cause and rerun the same "
            "command: finished points are skipped, the others resume (gce fit --resume)."
        )
        return 1
    console.print(
        f"all {len(sweep.points)} points done. Compare them: gce compare {sweep.directory}"
    )
    return 0


def summary(sweep: Sweep) -> Table:
    """The per-point status table."""
    table = Table(title=f"sweep {sweep.name} ({sweep.directory})", title_justify="left")
    columns = ("point", "status", "exit", "tries", "wall s", f"{sweep.final_stage} artifact")
    for column in columns:
        table.add_column(column, justify="right" if column in columns[2:5] else "left")
    colours = {
        "done": "green",
        "failed": "red",
        "running": "yellow",
        "pending": "dim",
        "interrupted": "magenta",
    }
    for point in sweep.points:
        entry = sweep.entry(point)
        status = entry["status"]
        artifact = entry.get("artifacts", {}).get(sweep.final_stage, {}).get("hash", "")
        wall = entry.get("wall_s")
        table.add_row(
            point.name,
            f"[{colours.get(status, 'white')}]{status}[/]",
            "" if entry.get("returncode") is None else str(entry["returncode"]),
            str(entry.get("attempts") or 0),
            "" if wall is None else f"{wall:.1f}",
            artifact,
        )
    return table
