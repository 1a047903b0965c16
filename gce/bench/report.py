"""Print a ``gce bench`` report as rich tables and write it as JSON."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table


def _num(value: Any, digits: int = 2) -> str:
    if value is None:
        return "-"
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, int | float):
        return f"{value:,.{digits}f}" if isinstance(value, float) else f"{value:,}"
    return str(value)


def measures_table(report: dict[str, Any]) -> Table:
    """One row per timed measure."""
    clock = report.get("options", {}).get("clock", "wall")
    title = f"gce bench: {report['config']} on {report['machine']['cpu']} ({clock} clock)"
    table = Table(title=title)
    for column in (
        "measure",
        "batch",
        "median s",
        "ms / object",
        "objects / s",
        "GFLOP / object",
        "GFLOP/s",
        "of limit",
        "peak RSS MB",
    ):
        table.add_column(column, justify="left" if column == "measure" else "right")

    def row(name: str, r: dict[str, Any], seconds: float, per_s: float | None) -> None:
        if "error" in r or "skipped" in r:
            table.add_row(name, _num(r.get("batch")), r.get("error") or r.get("skipped"))
            return
        batch = r.get("batch")
        table.add_row(
            name,
            _num(batch),
            _num(seconds, 3),
            _num(1e3 * seconds / batch if batch else None, 1),
            _num(per_s, 1),
            _num(r.get("gflop_per_object")),
            _num(r.get("achieved_gflops"), 1),
            _num(r.get("ratio_to_limit")),
            _num(r.get("peak_rss_mb"), 0),
        )

    def timing(r: dict[str, Any]) -> float:  # the median on the report's clock
        return r.get("cpu_median_s" if clock == "cpu" else "median_s", 0.0)

    for r in report.get("inference", []):
        name = "inference" + ("" if r.get("with_image_encoder") else " w/o image encoder")
        row(name, r, timing(r), r.get("objects_per_s"))
    for r in report.get("train_step", []):
        row("training step (fwd+bwd+opt)", r, r.get("step_s", 0.0), r.get("samples_per_s"))
    for r in report.get("stage2", []):
        row("stage-2 reconstruction", r, timing(r), r.get("objects_per_s"))
    for r in report.get("datamodule", []):
        if "error" in r:
            table.add_row("DataModule", "", r["error"])
            continue
        table.add_row(
            f"DataModule, {r['workers']} workers",
            _num(r["batch"]),
            _num(r["seconds"], 3),
            _num(1e3 * r["seconds"] / r["samples"], 1),
            _num(r["samples_per_s"], 1),
            "",
            "",
            "",
            _num(r["peak_rss_mb"], 0),
        )
    evaluate = report.get("evaluate")
    if evaluate:
        if "error" in evaluate:
            table.add_row("gce evaluate", "", evaluate["error"])
        else:
            table.add_row(
                f"gce evaluate, {evaluate['images']:,} images",
                "",
                _num(evaluate["seconds"], 3),
                _num(1e3 * evaluate["seconds"] / evaluate["images"], 2),
                _num(evaluate["images_per_s"], 0),
                "",
                "",
                "",
                _num(evaluate["peak_rss_mb"], 0),
            )
    return table


def targets_table(report: dict[str, Any]) -> Table:
    """The performance targets, met or not."""
    table = Table(title="targets")
    for column in ("target", "goal", "measured", "met", "note"):
        table.add_column(column)
    marks = {True: "[green]met[/]", False: "[red]not met[/]", None: "-"}
    for t in report.get("targets", []):
        table.add_row(t["target"], t["goal"], _num(t["measured"]), marks[t["met"]], t["note"])
    return table


def summary_lines(report: dict[str, Any]) -> list[str]:
    """Machine, limit and model lines printed above the tables."""
    m, mm, model = report["machine"], report["matmul"], report.get("model", {})
    lines = [
        f"{m['cpu']}, {m['logical_cpus']} logical CPUs, torch {m['torch']} "
        f"({m['torch_threads']} threads), load {m['load_average_at_start']} -> "
        f"{m.get('load_average_at_end')}",
        f"matmul limit {mm['practical_gflops']:.1f} GFLOP/s (float32, best run, "
        f"{mm.get('clock', 'wall')} clock)",
    ]
    if "gflop_per_object" in model:
        lines.append(
            f"{model['trainable_parameters'] / 1e6:.2f} M trainable parameters; "
            f"{model['gflop_per_object']:.2f} GFLOPs per object "
            f"({model['gflop_per_object_without_image_encoder']:.2f} without the image encoder)"
        )
    return lines


def print_report(report: dict[str, Any], console: Console | None = None) -> None:
    """Print the summary, the measures and the targets."""
    console = console or Console(highlight=False)
    for line in summary_lines(report):
        console.print(line, markup=False)
    console.print(measures_table(report))
    console.print(targets_table(report))


def write_report(report: dict[str, Any], path: str | Path) -> Path:
    """Write the report as indented JSON (parent folders created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=1, default=str) + "\n", encoding="utf-8")
    return path
