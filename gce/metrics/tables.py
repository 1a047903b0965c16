"""Metric tables: the rich terminal table and the Markdown / CSV / JSON files of ``gce evaluate``.

Every table names the protocol, the IoU variant (also used for the IoU-0.1 pose pre-filter) and
the symmetry table in its header, because the same predictions score very differently under
the legacy and corrected IoU (docs/reference-behaviour.md#what-changes-the-numbers).
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

from rich.table import Table

from gce.metrics.evaluate import EvaluationResult

_PRETTY = {"deg": "°", "cm": " cm"}


def header(result: EvaluationResult) -> str:
    """One-line description: protocol, IoU variant, symmetry table, image count."""
    kind = (
        "axis-0 NOCS quirk, as published"
        if result.iou_variant == "legacy"
        else "true extents, CATRE"
    )
    return (
        f"protocol {result.protocol.name} | IoU {result.iou_variant} ({kind}"
        f"; also the IoU-0.1 pose pre-filter) | symmetric: {result.protocol.symmetry_description()}"
        f" | {result.num_images} images"
    )


ABSENT_NOTE = (
    "A class with no ground-truth object in the test set scores 0 (nan if it was predicted) "
    "and enters the mean over classes as such, as the NOCS reference evaluation does; "
    "`gce compare`, averaging runs over seeds, leaves a run's nan cell out of that mean."
)
"""The caption under every protocol table: what an absent class does to the mean."""


def _fmt(value: float, digits: int = 1) -> str:
    return "nan" if math.isnan(value) else f"{value:.{digits}f}"


def _rows(result: EvaluationResult) -> tuple[list[str], list[list[float]], list[str]]:
    names = result.metric_names(headline=True)
    metrics = result.metrics(headline=True)
    labels = [*result.classes, "mean"]
    values = [[metrics[n]["per_class"][c] for n in names] for c in result.classes] + [
        [metrics[n]["mean"] for n in names]
    ]
    return names, values, labels


def rich_table(result: EvaluationResult) -> Table:
    """The terminal table: one row per class plus the mean, AP in percent."""
    names, values, labels = _rows(result)
    table = Table(
        title=header(result), title_justify="left", caption=ABSENT_NOTE, caption_justify="left"
    )
    table.add_column("class", style="bold")
    for name in names:
        table.add_column(name, justify="right")
    for label, row in zip(labels, values, strict=True):
        style = "bold" if label == "mean" else None
        table.add_row(label, *[_fmt(v) for v in row], style=style, end_section=label == labels[-2])
    return table


def visibility_note(result: EvaluationResult) -> str:
    """The line under the visibility table: the binning rule, or why there is no table."""
    vis = result.visibility
    if vis is not None and vis.absent is not None:
        return f"visibility breakdown: {vis.absent}"
    return (
        "by GT visible fraction (COCO area-range rule: GT outside a bin and the predictions "
        "matched to them are ignored; an unmatched prediction counts in the bin of the "
        "same-class GT it overlaps most, or in every bin when it overlaps none); mean over "
        "classes with GT in the bin"
    )


def _binned_rows(result: EvaluationResult) -> tuple[list[str], list[tuple[str, int, list[float]]]]:
    names = result.metric_names(headline=True)
    rows = []
    for entry in result.binned_metrics(headline=True) or []:
        values = [entry["metrics"][n]["mean"] for n in names]
        rows.append((entry["bin"], entry["num_gt"], values))
    return names, rows


def rich_visibility_table(result: EvaluationResult) -> Table | None:
    """The terminal table of the visibility breakdown (mean over classes per bin), if any."""
    if result.visibility is None or result.visibility.absent is not None:
        return None
    names, rows = _binned_rows(result)
    table = Table(title=f"{header(result)} | by GT visible fraction", title_justify="left")
    table.add_column("visible", style="bold")
    table.add_column("GT", justify="right")
    for name in names:
        table.add_column(name, justify="right")
    for label, count, values in rows:
        table.add_row(label, str(count), *[_fmt(v) for v in values])
    table.caption = visibility_note(result)
    return table


def to_markdown(result: EvaluationResult) -> str:
    """The table as Markdown, with the header line above it (and the visibility breakdown)."""
    names, values, labels = _rows(result)
    lines = [f"**{header(result)}**", "", "| class | " + " | ".join(names) + " |"]
    lines.append("|---|" + "---:|" * len(names))
    for label, row in zip(labels, values, strict=True):
        cells = " | ".join(_fmt(v) for v in row)
        lines.append(f"| {'**mean**' if label == 'mean' else label} | {cells} |")
    lines += ["", ABSENT_NOTE]
    if result.ties is not None:
        lines += ["", f"> Tie warning: {result.ties.message()}"]
    if result.visibility is not None:
        lines += ["", f"By GT visible fraction: {visibility_note(result)}."]
        bin_names, rows = _binned_rows(result)
        if rows:
            lines += ["", "| visible | GT | " + " | ".join(bin_names) + " |"]
            lines.append("|---|---:|" + "---:|" * len(bin_names))
            for label, count, row in rows:
                lines.append(f"| {label} | {count} | " + " | ".join(_fmt(v) for v in row) + " |")
    return "\n".join(lines) + "\n"


def to_csv(result: EvaluationResult) -> str:
    """The table as CSV (percent, 4 decimals), with protocol and IoU variant columns."""
    names, values, labels = _rows(result)
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["protocol", "iou", "class", *names])
    for label, row in zip(labels, values, strict=True):
        writer.writerow(
            [result.protocol.name, result.iou_variant, label, *[_fmt(v, 4) for v in row]]
        )
    return buffer.getvalue()


def visibility_csv(result: EvaluationResult) -> str | None:
    """The breakdown as CSV (one row per bin and class, and the mean), or None without one."""
    binned = result.binned_metrics(headline=True)
    if binned is None:
        return None
    names = result.metric_names(headline=True)
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["protocol", "iou", "visible", "class", "num_gt", *names])
    for entry in binned:
        counts = entry["num_gt_per_class"]
        for label in [*result.classes, "mean"]:
            values = [
                entry["metrics"][n]["mean"]
                if label == "mean"
                else entry["metrics"][n]["per_class"][label]
                for n in names
            ]
            count = entry["num_gt"] if label == "mean" else counts[label]
            writer.writerow(
                [
                    result.protocol.name,
                    result.iou_variant,
                    entry["bin"],
                    label,
                    count,
                    *[_fmt(v, 4) for v in values],
                ]
            )
    return buffer.getvalue()


def to_json(result: EvaluationResult) -> str:
    """``metrics.json``: thresholds, unrounded AP arrays, metrics in percent; NaN as null."""
    return json.dumps(result.to_json(), indent=2, allow_nan=False) + "\n"


def write_tables(result: EvaluationResult, out_dir: str | Path, suffix: str = "") -> list[Path]:
    """Write ``metrics{suffix}.md``, ``.csv`` and ``.json`` into ``out_dir``.

    With a visibility breakdown also ``metrics_by_visibility{suffix}.csv``.

    Args:
        result: The evaluation.
        out_dir: Output folder (created).
        suffix: Appended to the file stem (e.g. ``-corrected``).

    Returns:
        The written paths.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for extension, text in (
        ("md", to_markdown(result)),
        ("csv", to_csv(result)),
        ("json", to_json(result)),
    ):
        path = out_dir / f"metrics{suffix}.{extension}"
        path.write_text(text, encoding="utf-8")
        paths.append(path)
    binned = visibility_csv(result)
    if binned is not None:
        path = out_dir / f"metrics_by_visibility{suffix}.csv"
        path.write_text(binned, encoding="utf-8")
        paths.append(path)
    return paths
