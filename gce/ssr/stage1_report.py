"""The stage-1 reconstruction report in the paper's appendix format (chamfer ×10⁻³).

The table follows the appendix's "Reconstruction performance for the categories in
HouseCat6D" (one row of per-category values, then ``Average``).

The metric is the squared, two-way, mean-over-points chamfer distance between each training
instance's reconstruction and its complete ground-truth cloud, in NOCS space (shapes divided
by their size), as the paper evaluates (appendix, "Evaluation on Instance Reconstruction").
A category's value is the mean over its instances; ``Average`` is the mean over categories
(the paper's 2.39 is the unweighted mean of its ten category values).

The report also lists, per category, the curriculum's phases with the training loss at the
end of each, so the phase-by-phase decrease is visible. Writers: Markdown, CSV and JSON.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
from pathlib import Path
from typing import Any

from gce.ssr.artifact_files import write_report_files
from gce.ssr.stage1_artifact import Stage1Artifact

__all__ = ["ReconstructionReport", "reconstruction_report", "write_report"]

SCALE = 1e3
"""Values are reported ×10⁻³, i.e. multiplied by 1000."""


@dataclasses.dataclass
class ReconstructionReport:
    """Per-category reconstruction chamfer of a stage-1 artifact.

    Attributes:
        categories: Names of the trained categories, id order.
        chamfer: Per category, mean chamfer ×10⁻³ over its instances (NOCS space).
        instances: Per category, number of instances.
        average: Mean of the category values (×10⁻³).
        phases: Per category, ``(phase, start epoch, end epoch, reason, end loss)`` records;
            the end loss is the raw training loss (training frame).
        frame: Frame the model was trained in.
    """

    categories: list[str]
    chamfer: dict[str, float]
    instances: dict[str, int]
    average: float
    phases: dict[str, list[dict[str, Any]]]
    frame: str

    def to_markdown(self) -> str:
        """The paper-format table, then the curriculum schedule."""
        header = ["Category", *self.categories, "Average"]
        values = ["Chamfer Distance", *[f"{self.chamfer[c]:.2f}" for c in self.categories]]
        values.append(f"{self.average:.2f}")
        counts = ["Instances", *[str(self.instances[c]) for c in self.categories], ""]
        lines = [
            "# Stage 1: shape reconstruction",
            "",
            "Chamfer distance (×10⁻³): squared, two-way, mean over points, NOCS space; per "
            "category the mean over its training instances, Average = mean over categories. "
            f"Trained in the `{self.frame}` frame.",
            "",
            _row(header),
            _row(["---"] * len(header)),
            _row(values),
            _row(counts),
            "",
            "## Curriculum",
            "",
            _row(["Category", "Phase", "Epochs", "Ended by", "Loss at end (×10⁻³)"]),
            _row(["---"] * 5),
        ]
        for name in self.categories:
            for record in self.phases.get(name, []):
                end = record.get("end_epoch")
                epochs = f"{record['start_epoch']}-{end if end is not None else ''}"
                loss = record.get("end_loss")
                loss_text = f"{loss * SCALE:.3f}" if loss is not None else ""
                lines.append(
                    _row([name, record["phase"], epochs, record.get("reason") or "end", loss_text])
                )
        return "\n".join(lines) + "\n"

    def to_csv(self) -> str:
        """``category,instances,chamfer_e-3`` rows, then the ``Average`` row."""
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(["category", "instances", "chamfer_e-3"])
        for name in self.categories:
            writer.writerow([name, self.instances[name], f"{self.chamfer[name]:.6f}"])
        writer.writerow(["Average", sum(self.instances.values()), f"{self.average:.6f}"])
        return buffer.getvalue()

    def to_json(self) -> str:
        """Everything, with the metric's definition."""
        payload = dataclasses.asdict(self)
        payload["metric"] = (
            "chamfer distance x1e-3: squared, two-way, mean over points, NOCS space; per "
            "category mean over instances; average = mean over categories"
        )
        return json.dumps(payload, indent=1) + "\n"


def _row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def reconstruction_report(artifact: Stage1Artifact) -> ReconstructionReport:
    """The report of a stage-1 artifact (its per-instance NOCS-space chamfers).

    Only categories with training instances appear (the others have no model).
    """
    chamfer: dict[str, float] = {}
    counts: dict[str, int] = {}
    names = [artifact.category_names[k] for k in artifact.trained_categories()]
    for category in artifact.trained_categories():
        name = artifact.category_names[category]
        values = [item.chamfer for item in artifact.instances if item.category == category]
        counts[name] = len(values)
        chamfer[name] = SCALE * sum(values) / len(values)
    average = sum(chamfer.values()) / len(chamfer) if chamfer else float("nan")
    return ReconstructionReport(
        categories=names,
        chamfer=chamfer,
        instances=counts,
        average=average,
        phases={name: list(records) for name, records in artifact.schedule.items()},
        frame=artifact.frame,
    )


def write_report(report: ReconstructionReport, directory: Path | str) -> dict[str, Path]:
    """Write ``reconstruction.md``, ``reconstruction.csv`` and ``reconstruction.json``.

    Returns:
        The written paths by format (``markdown``, ``csv``, ``json``).
    """
    return write_report_files(report, directory, "reconstruction")
