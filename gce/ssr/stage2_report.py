"""Stage-2 validation report: reconstruction from partial clouds vs the prototype alone.

The acceptance check of stage 2: its reconstruction of held-out views must beat the category
prototype c^k (the mean-shape prior). For every instance of the validation split (``val``:
new views of training instances or validation-only instances, never a test scene) the
chamfer distance — squared, two-way, mean over points, ×10⁻³, NOCS space as the paper's
appendix evaluates — is computed between

- the stage-2 reconstruction from the observed, centred partial cloud and the complete GT
  cloud, and
- the prototype c^k alone and the same GT cloud,

side by side per category (mean over the category's samples) and averaged over categories,
and again per bin of the object's visible fraction (``visib_fract``, the bins of
:mod:`gce.metrics.visibility`), when the data gives it (SynthCat), so the report shows how the
reconstruction degrades as less of the object is seen. Writers: Markdown, CSV and JSON
(``stage2.{md,csv,json}``).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from gce.geometry.chamfer import chamfer_distance
from gce.metrics.visibility import DEFAULT_BINS, bin_labels, bin_of
from gce.ssr.artifact_files import write_report_files
from gce.ssr.shape_bank import ShapeBank

__all__ = ["Stage2Report", "evaluate_stage2", "write_stage2_report"]

SCALE = 1e3


@dataclasses.dataclass
class Stage2Report:
    """Per-category chamfer ×10⁻³ of the stage-2 reconstruction and of the prototype.

    Attributes:
        split: The evaluated split.
        categories: Category names with at least one sample.
        samples: Per category, evaluated samples (object views).
        stage2: Per category, mean chamfer of the stage-2 reconstruction.
        prototype: Per category, mean chamfer of the prototype alone.
        stage2_average: Mean of the category values.
        prototype_average: Mean of the category values.
        by_visibility: Per visible-fraction bin label: ``samples``, ``stage2`` and
            ``prototype`` per category and their ``*_average`` (bins without samples are
            left out); None when the data gives no visible fraction.
        visibility_absent: Why there is no breakdown (None when there is one).
    """

    split: str
    categories: list[str]
    samples: dict[str, int]
    stage2: dict[str, float]
    prototype: dict[str, float]
    stage2_average: float
    prototype_average: float
    by_visibility: dict[str, dict[str, Any]] | None = None
    visibility_absent: str | None = None

    @property
    def beats_prototype(self) -> bool:
        """Whether the stage-2 average is below the prototype's."""
        return self.stage2_average < self.prototype_average

    def to_markdown(self) -> str:
        """The side-by-side table."""
        header = ["Category", *self.categories, "Average"]
        rows = [
            ["Stage 2 (partial input)", *[f"{self.stage2[c]:.2f}" for c in self.categories]],
            ["Prototype alone", *[f"{self.prototype[c]:.2f}" for c in self.categories]],
        ]
        rows[0].append(f"{self.stage2_average:.2f}")
        rows[1].append(f"{self.prototype_average:.2f}")
        counts = ["Samples", *[str(self.samples[c]) for c in self.categories], ""]
        lines = [
            "# Stage 2: shape reconstruction from partial observations",
            "",
            f"Chamfer distance (×10⁻³): squared, two-way, mean over points, NOCS space, against "
            f"the complete GT cloud; `{self.split}` split (never a test scene); "
            "per category the mean over its object views, Average = mean over categories.",
            "",
            _row(header),
            _row(["---"] * len(header)),
            *[_row(r) for r in rows],
            _row(counts),
            "",
            f"Stage 2 {'beats' if self.beats_prototype else 'does NOT beat'} the prototype.",
            "",
            *self._visibility_lines(),
        ]
        return "\n".join(lines) + "\n"

    def _visibility_lines(self) -> list[str]:
        if self.by_visibility is None:
            return [f"By visible fraction: {self.visibility_absent}"]
        lines = [
            "## By visible fraction of the object",
            "",
            "Chamfer ×10⁻³ as above, over the views whose visible fraction lies in the bin "
            "(per category mean, then mean over the categories present in the bin).",
            "",
            _row(["Visible", "Samples", "Stage 2", "Prototype"]),
            _row(["---"] * 4),
        ]
        for label, entry in self.by_visibility.items():
            lines.append(
                _row(
                    [
                        label,
                        str(sum(entry["samples"].values())),
                        f"{entry['stage2_average']:.2f}",
                        f"{entry['prototype_average']:.2f}",
                    ]
                )
            )
        return lines

    def to_csv(self) -> str:
        """``category,samples,stage2_e-3,prototype_e-3`` rows, then ``Average``."""
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(["category", "samples", "stage2_e-3", "prototype_e-3", "visible"])
        for name in self.categories:
            writer.writerow(
                [
                    name,
                    self.samples[name],
                    f"{self.stage2[name]:.6f}",
                    f"{self.prototype[name]:.6f}",
                    "all",
                ]
            )
        writer.writerow(
            [
                "Average",
                sum(self.samples.values()),
                f"{self.stage2_average:.6f}",
                f"{self.prototype_average:.6f}",
                "all",
            ]
        )
        for label, entry in (self.by_visibility or {}).items():
            for name in entry["stage2"]:
                writer.writerow(
                    [
                        name,
                        entry["samples"][name],
                        f"{entry['stage2'][name]:.6f}",
                        f"{entry['prototype'][name]:.6f}",
                        label,
                    ]
                )
            writer.writerow(
                [
                    "Average",
                    sum(entry["samples"].values()),
                    f"{entry['stage2_average']:.6f}",
                    f"{entry['prototype_average']:.6f}",
                    label,
                ]
            )
        return buffer.getvalue()

    def to_json(self) -> str:
        """Everything, with the metric's definition."""
        payload: dict[str, Any] = dataclasses.asdict(self)
        payload["beats_prototype"] = self.beats_prototype
        payload["metric"] = (
            "chamfer distance x1e-3: squared, two-way, mean over points, NOCS space, vs the "
            "complete GT cloud; per category mean over samples; average = mean over categories"
        )
        return json.dumps(payload, indent=1) + "\n"


def _row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


@torch.no_grad()
def evaluate_stage2(
    bank: ShapeBank,
    batches: Iterable[dict[str, Any]],
    targets: Callable[[list[str]], Tensor],
    split: str = "val",
    visibility_bins: tuple[float, ...] = DEFAULT_BINS,
) -> Stage2Report:
    """Score the bank's reconstructions and prototypes against complete GT clouds.

    Args:
        bank: The shape bank (stage-1 models + stage-2 regressor).
        batches: Un-augmented pose-sample batches (``points``, ``category``, ``model_id``,
            optionally ``visib_fract``: -1 or absent where unknown).
        targets: Complete GT clouds ``(B, M, 3)`` in the stage-1 frame for a list of model ids.
        split: Name of the split, for the report.
        visibility_bins: Bin edges of the breakdown by visible fraction.
    """
    k = len(bank.category_names)
    bins = len(visibility_bins) - 1
    sums = torch.zeros(2, k, dtype=torch.float64)
    counts = torch.zeros(k, dtype=torch.int64)
    bin_sums = torch.zeros(bins, 2, k, dtype=torch.float64)
    bin_counts = torch.zeros(bins, k, dtype=torch.int64)
    unknown = 0
    for batch in batches:
        if "points" not in batch:
            continue
        points = batch["points"].float()
        observed = points - points.mean(dim=1, keepdim=True)
        category = batch["category"].long()
        target = targets(list(batch["model_id"])).to(bank.prototypes)
        predicted = bank.reconstruct(observed.to(bank.prototypes), category)
        prototype = bank.mean_shape(category)
        scale = torch.ones(len(target), dtype=torch.float64, device=target.device)
        if bank.frame != "nocs":  # NOCS space: divide by the GT cloud's box diagonal
            scale = (target.amax(1) - target.amin(1)).norm(dim=-1).double().pow(2)
        visib = batch.get("visib_fract")
        which = (
            torch.from_numpy(bin_of(visib.double().cpu().numpy(), visibility_bins))
            if visib is not None
            else torch.full((len(category),), -1, dtype=torch.int64)
        )
        unknown += int((which < 0).sum())
        for row, shape in enumerate((predicted, prototype)):
            value = chamfer_distance(shape, target, reduction="none").double() / scale
            sums[row].index_add_(0, category.cpu(), value.cpu())
            for b in range(bins):
                chosen = which == b
                bin_sums[b, row].index_add_(0, category.cpu()[chosen], value.cpu()[chosen])
        counts.index_add_(0, category.cpu(), torch.ones_like(category.cpu()))
        for b in range(bins):
            chosen = category.cpu()[which == b]
            bin_counts[b].index_add_(0, chosen, torch.ones_like(chosen))
    seen = [c for c in range(k) if counts[c] > 0]
    names = [bank.category_names[c] for c in seen]
    stage2 = {bank.category_names[c]: SCALE * float(sums[0, c] / counts[c]) for c in seen}
    proto = {bank.category_names[c]: SCALE * float(sums[1, c] / counts[c]) for c in seen}

    def average(values: dict[str, float]) -> float:
        return sum(values.values()) / len(values) if values else float("nan")

    by_visibility: dict[str, dict[str, Any]] | None = None
    absent = None
    if unknown:
        absent = (
            f"unavailable: {unknown} of {int(counts.sum())} views have no visible fraction "
            "(only SynthCat labels record it)."
        )
    else:
        by_visibility = {}
        for b, label in enumerate(bin_labels(visibility_bins)):
            present = [c for c in range(k) if bin_counts[b, c] > 0]
            if not present:
                continue
            values = [
                {bank.category_names[c]: SCALE * float(bin_sums[b, r, c] / bin_counts[b, c])
                 for c in present}
                for r in (0, 1)
            ]  # fmt: skip
            by_visibility[label] = {
                "samples": {bank.category_names[c]: int(bin_counts[b, c]) for c in present},
                "stage2": values[0],
                "prototype": values[1],
                "stage2_average": average(values[0]),
                "prototype_average": average(values[1]),
            }
    return Stage2Report(
        split=split,
        categories=names,
        samples={bank.category_names[c]: int(counts[c]) for c in seen},
        stage2=stage2,
        prototype=proto,
        stage2_average=average(stage2),
        prototype_average=average(proto),
        by_visibility=by_visibility,
        visibility_absent=absent,
    )


def write_stage2_report(report: Stage2Report, directory: Path | str) -> dict[str, Path]:
    """Write ``stage2.md``, ``stage2.csv`` and ``stage2.json``; return the paths by format."""
    return write_report_files(report, directory, "stage2")
