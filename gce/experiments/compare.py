"""Compare finished runs: one table of test metrics, per category and mean ± std over seeds.

``gce compare RUNS... | SWEEP_DIR`` (docs/experiments.md) reads only files, so its output is the
same
whether wandb ran online, offline or not at all. A run is a pose artifact
(``<store>/pose/<hash>/`` with ``artifact.json`` and the ``metrics.json`` that
:func:`gce.metrics.tables.write_tables` writes); the arguments may be artifact directories,
run log directories (``<runs>/<recipe>/pose/<stamp>-<hash6>/``), sweep directories (holding
``sweep.json``, :mod:`gce.experiments.sweep`) or any folder searched for artifacts (``runs/``).

Runs are grouped by recipe and their overrides except the seed keys (``seed`` and
``<stage>.seed``, or the sweep's ``--seed-keys``); each group shows the mean and the sample
standard deviation (n − 1) over its runs of every metric, for each category and for the
protocol's mean over categories. The group label lists only the overrides that differ
between groups, as short value labels (:mod:`gce.pipeline.naming`). All runs must share one
protocol and IoU variant: the same predictions score very differently under the legacy and
corrected IoU (docs/reference-behaviour.md#what-changes-the-numbers).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from gce.errors import UserError
from gce.experiments.sweep import read_state
from gce.pipeline import naming
from gce.registry import nearest

RECORD = "artifact.json"
METRICS = "metrics.json"
SWEEP_FILE = "sweep.json"
MEAN = "mean"
_BUILTIN = "(built-in)"
DEFAULT_METRICS = ("IoU25", "IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm")
"""The headline columns (paper Table 1), those present in the runs."""


@dataclasses.dataclass(frozen=True)
class RunMetrics:
    """The test metrics of one finished run.

    Attributes:
        path: Its artifact directory.
        hash: Its artifact hash.
        recipe: The recipe file it ran.
        overrides: Its overrides as ``key -> value`` (last one wins), in order.
        seed: Its seed (from a seed-key override, else its config), or None.
        seed_keys: The keys treated as seeds when grouping.
        protocol: Evaluation protocol.
        iou: IoU variant.
        classes: Category names in table order.
        metrics: ``{metric: {"mean": pct, "per_class": {class: pct}}}`` (NaN where null).
        plugins: ``group/name distribution version`` of every component the run used (from
            its ``artifact.json``; empty for artifacts written before plugins were recorded).
        torch_threads: The torch intra-op thread count the run trained with (None for
            artifacts written before it was recorded). Not part of the hash, but float
            results depend on it.
    """

    path: Path
    hash: str
    recipe: str
    overrides: dict[str, str]
    seed: int | None
    seed_keys: tuple[str, ...]
    protocol: str
    iou: str
    classes: tuple[str, ...]
    metrics: dict[str, dict[str, Any]]
    plugins: tuple[str, ...] = ()
    torch_threads: int | None = None

    def group_key(self) -> tuple[str, tuple[tuple[str, str], ...]]:
        """Recipe, non-seed overrides and plugin versions: equal keys differ only in seed.

        A run computed by another version of a third-party plugin is another configuration,
        never a seed of the same one; it is labelled ``plugin=<component> <distribution>
        <version>``.
        """
        kept = tuple((k, v) for k, v in self.overrides.items() if k not in self.seed_keys)
        plugins = tuple(("plugin", p) for p in self.plugins if not p.endswith(_BUILTIN))
        return self.recipe, kept + plugins

    def value(self, metric: str, category: str) -> float:
        """The metric in percent for one category, or ``mean`` over categories."""
        entry = self.metrics[metric]
        raw = entry["mean"] if category == MEAN else entry["per_class"].get(category)
        return math.nan if raw is None else float(raw)


def _overrides(items: Iterable[str]) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in items:
        key, _, value = item.partition("=")
        out.pop(key, None)
        out[key] = value
    return out


def read_run(
    path: str | Path,
    seed_keys: Sequence[str] | None = None,
    overrides: Sequence[str] | None = None,
) -> RunMetrics:
    """Read one finished artifact directory.

    Args:
        path: Directory with ``artifact.json`` and ``metrics.json``.
        seed_keys: Override keys that are seeds (default ``seed`` and ``<stage>.seed``).
        overrides: The overrides to label the run with instead of those recorded in the
            artifact (a sweep's point reusing an artifact another sweep trained is labelled by
            its own grid values).

    Raises:
        UserError: A file is missing or malformed.
    """
    path = Path(path)
    try:
        record = json.loads((path / RECORD).read_text(encoding="utf-8"))
        table = json.loads((path / METRICS).read_text(encoding="utf-8"))
    except FileNotFoundError as error:
        raise UserError(
            f"{path}: not a finished run ({Path(error.filename).name} is missing). Pass pose "
            "artifact directories, run directories or a sweep directory."
        ) from None
    except json.JSONDecodeError as error:
        raise UserError(f"{path}: unreadable JSON ({error}); rerun that point.") from None
    try:
        stage = record["stage"]
        keys = tuple(seed_keys) if seed_keys else ("seed", f"{stage}.seed")
        given = record.get("overrides", []) if overrides is None else overrides
        parsed = _overrides(given)
        seed = next((parsed[k] for k in reversed(keys) if k in parsed), None)
        if seed is None:
            seed = (record.get("config") or {}).get("seed")
        threads = record.get("torch_threads")
        return RunMetrics(
            path=path,
            hash=str(record["hash"]),
            recipe=str(record.get("recipe", "")),
            overrides=parsed,
            seed=None if seed is None else int(seed),
            seed_keys=keys,
            protocol=str(table["protocol"]),
            iou=str(table["iou"]),
            classes=tuple(table["classes"]),
            metrics=dict(table["metrics"]),
            plugins=_plugins(record.get("plugins") or []),
            torch_threads=None if threads is None else int(threads),
        )
    except (KeyError, TypeError, ValueError) as error:
        raise UserError(
            f"{path}: {RECORD} or {METRICS} lacks an expected field ({error}); it was not "
            "written by `gce fit` / `gce evaluate`."
        ) from None


def _plugins(records: Sequence[dict[str, Any]]) -> tuple[str, ...]:
    """``group/name distribution version`` per recorded component (gce's own marked built-in)."""
    out = []
    for record in records:
        text = f"{record['component']} {record['distribution']} {record['version']}"
        if record.get("editable_source_sha256"):
            text += f" src:{str(record['editable_source_sha256'])[:12]}"
        if record["distribution"] == "gce":
            text += f" {_BUILTIN}"
        out.append(text)
    return tuple(out)


def _is_run(path: Path) -> bool:
    return (path / RECORD).is_file() and (path / METRICS).is_file()


def _from_run_dir(path: Path) -> Path | None:
    """The artifact of a run log directory ``<runs>/<recipe>/<stage>/<stamp>-<hash6>``."""
    recipe = path / "recipe.yaml"
    if not recipe.is_file() or "-" not in path.name:
        return None
    data = yaml.safe_load(recipe.read_text(encoding="utf-8")) or {}
    store = (data.get("paths") or {}).get("artifacts")
    root = Path(store) if store else path.parents[2] / "artifacts"
    prefix = path.name.rsplit("-", 1)[-1]
    for candidate in sorted((root / path.parent.name).glob(f"{prefix}*")):
        if _is_run(candidate):
            record = json.loads((candidate / RECORD).read_text(encoding="utf-8"))
            if Path(record.get("run_dir", "")).name == path.name:
                return candidate
    return None


def _from_sweep(path: Path) -> list[RunMetrics]:
    state = read_state(path / SWEEP_FILE)
    stage = state.get("final_stage", "pose")
    keys = state.get("grid", {}).get("seed_keys") or None
    runs = []
    for point in state.get("points", []):
        artifact = point.get("artifacts", {}).get(stage)
        if point.get("status") == "done" and artifact and _is_run(Path(artifact["path"])):
            given = point.get("overrides")
            if given is not None:  # the sweep's own view: its fixed overrides, then the point's
                given = [*state.get("grid", {}).get("fixed", []), *given]
            runs.append(read_run(artifact["path"], keys, given))
    if not runs:
        counts: dict[str, int] = {}
        for point in state.get("points", []):
            counts[point.get("status", "?")] = counts.get(point.get("status", "?"), 0) + 1
        listed = ", ".join(f"{n} {s}" for s, n in sorted(counts.items())) or "no points"
        raise UserError(
            f"sweep {path} has no finished runs with test metrics ({listed}). Run "
            f"`{state.get('command', 'gce sweep ...')}` again to finish it."
        )
    return runs


def find_runs(paths: Sequence[str | Path]) -> list[RunMetrics]:
    """Collect finished runs from artifact, run, sweep or parent directories.

    Raises:
        UserError: A path does not exist or holds no finished run.
    """
    runs: list[RunMetrics] = []
    for raw in paths:
        path = Path(raw)
        if not path.is_dir():
            raise UserError(f"{path}: no such directory. Pass run, artifact or sweep folders.")
        if (path / SWEEP_FILE).is_file():
            runs.extend(_from_sweep(path))
            continue
        if _is_run(path):
            runs.append(read_run(path))
            continue
        artifact = _from_run_dir(path)
        if artifact is not None:
            runs.append(read_run(artifact))
            continue
        found = sorted(
            p.parent
            for p in path.rglob(METRICS)
            if _is_run(p.parent) and not any(part.startswith(".") for part in p.parts)
        )
        if not found:
            raise UserError(
                f"{path}: no finished runs found (no folder with {RECORD} and {METRICS} under "
                "it; shape-stage artifacts have no test metrics). Finish a run with `gce fit` "
                "or `gce sweep`, or pass its artifact directory."
            )
        runs.extend(read_run(p) for p in found)
    unique: dict[tuple[str, str], RunMetrics] = {}
    for run in runs:
        unique.setdefault((run.hash, str(run.path.resolve())), run)
    return list(unique.values())


@dataclasses.dataclass(frozen=True)
class GroupStats:
    """Runs that differ only in seed, and their statistics.

    Attributes:
        label: The overrides that distinguish this group (or the recipe name).
        runs: The runs.
        stats: ``(category or "mean", metric) -> (mean, sample std)``; std NaN for one run.
    """

    label: str
    runs: tuple[RunMetrics, ...]
    stats: dict[tuple[str, str], tuple[float, float]]

    @property
    def seeds(self) -> list[int | None]:
        """The seeds of the runs."""
        return [r.seed for r in self.runs]


@dataclasses.dataclass(frozen=True)
class Comparison:
    """The comparison table.

    Attributes:
        protocol: Evaluation protocol shared by all runs.
        iou: IoU variant shared by all runs.
        classes: Categories.
        metrics: Metric columns.
        groups: One per distinct non-seed configuration, in first-seen order.
        notes: Caveats printed under the table (runs trained at different thread counts).
    """

    protocol: str
    iou: str
    classes: tuple[str, ...]
    metrics: tuple[str, ...]
    groups: tuple[GroupStats, ...]
    notes: tuple[str, ...] = ()

    @property
    def rows(self) -> tuple[str, ...]:
        """Categories then ``mean``."""
        return (*self.classes, MEAN)


def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    finite = np.asarray([v for v in values if not math.isnan(v)], dtype=float)
    if finite.size == 0:
        return math.nan, math.nan
    std = float(finite.std(ddof=1)) if finite.size > 1 else math.nan
    return float(finite.mean()), std


def _label(
    key: tuple[str, tuple[tuple[str, str], ...]], keys: list[Any], short: bool = True
) -> str:
    """The overrides that tell this group from the others (short value labels if ``short``)."""
    recipes = {k[0] for k in keys}
    counts: dict[tuple[str, str], int] = {}
    for _, overrides in keys:
        for item in overrides:
            counts[item] = counts.get(item, 0) + 1
    varying = [
        # a whole component node shows as its name (gce.pipeline.naming); plugin versions as is
        naming.override_label(f"{k}={v}") if short and k != "plugin" else f"{k}={v}"
        for k, v in key[1]
        if counts[(k, v)] < len(keys)
    ]
    parts = ([Path(key[0]).stem] if len(recipes) > 1 else []) + varying
    return " ".join(parts) or Path(key[0]).stem or "run"


def _labels(keys: list[Any]) -> list[str]:
    """One label per group: short ones, or the full overrides where short ones would collide."""
    short = [_label(key, keys) for key in keys]
    if len(set(short)) == len(short):
        return short
    return [_label(key, keys, short=False) for key in keys]


def compare(runs: Sequence[RunMetrics], metrics: Sequence[str] | None = None) -> Comparison:
    """Group runs by their non-seed overrides and aggregate each metric over seeds.

    Args:
        runs: Finished runs (:func:`find_runs`).
        metrics: Metric columns (default: the headline metrics present in every run).

    Raises:
        UserError: No runs, runs of different protocols / IoU variants, or an unknown metric.
    """
    if not runs:
        raise UserError("no finished runs to compare.")
    first = runs[0]
    for run in runs[1:]:
        if (run.protocol, run.iou, run.classes) != (first.protocol, first.iou, first.classes):
            raise UserError(
                f"{run.path} was evaluated with protocol {run.protocol} / IoU {run.iou}, "
                f"{first.path} with {first.protocol} / {first.iou}: their numbers are not "
                "comparable. Compare them separately."
            )
    common = [m for m in first.metrics if all(m in r.metrics for r in runs)]
    if metrics is None:
        chosen = [m for m in DEFAULT_METRICS if m in common] or common
    else:
        chosen = list(metrics)
        for name in chosen:
            if name not in common:
                guess = nearest(name, common)
                hint = f" Did you mean '{guess}'?" if guess else ""
                raise UserError(
                    f"--metrics: '{name}' is not in every run's metrics.json.{hint} "
                    f"Available: {', '.join(common)}."
                )
    grouped: dict[Any, list[RunMetrics]] = {}
    for run in runs:
        grouped.setdefault(run.group_key(), []).append(run)
    keys = list(grouped)
    labels = dict(zip(keys, _labels(keys), strict=True))
    groups = []
    for key, members in grouped.items():
        members.sort(key=lambda r: (r.seed is None, r.seed or 0))
        stats = {
            (row, metric): _mean_std([r.value(metric, row) for r in members])
            for row in (*first.classes, MEAN)
            for metric in chosen
        }
        groups.append(GroupStats(labels[key], tuple(members), stats))
    note = thread_note(runs)
    return Comparison(
        first.protocol,
        first.iou,
        first.classes,
        tuple(chosen),
        tuple(groups),
        (note,) if note else (),
    )


def thread_note(runs: Sequence[RunMetrics]) -> str | None:
    """A caveat when the runs were trained at more than one torch thread count, else None."""
    counts = sorted({r.torch_threads for r in runs if r.torch_threads is not None})
    if len(counts) < 2:
        return None
    per_count = ", ".join(f"{sum(r.torch_threads == c for r in runs)} at {c}" for c in counts)
    return (
        f"The runs were trained at different torch thread counts ({per_count}; "
        "`torch_threads` in compare_runs.csv): float sums run in another order at another "
        "count, so a run repeats only at its own count and two counts are two draws of "
        "training noise, like two seeds."
    )


# ----------------------------------------------------------------------------- output
def _cell(mean: float, std: float) -> str:
    if math.isnan(mean):
        return "nan"
    return f"{mean:.1f}" if math.isnan(std) else f"{mean:.1f} ± {std:.1f}"


def seed_list(seeds: Iterable[Any]) -> str:
    """Seeds as ``0,1,2`` (``?`` for a run whose seed is unknown)."""
    return ",".join("?" if s is None else str(s) for s in seeds)


def header(comparison: Comparison) -> str:
    """One line: protocol, IoU variant and what the cells hold."""
    return (
        f"protocol {comparison.protocol} | IoU {comparison.iou} | AP in %, mean ± sample std "
        "(n − 1) over seeds"
    )


ABSENT_NOTE = (
    "A run's nan cell (a class predicted but absent from its test set) is left out of that "
    "cell's mean over seeds; each run's own mean over categories follows the protocol, where "
    "an absent class scores 0, as the NOCS reference evaluation does."
)
"""The caption under every comparison table: how absent classes enter the two means."""


def to_markdown(comparison: Comparison) -> str:
    """Two Markdown tables: mean over categories per group, then every category per group."""
    names = comparison.metrics
    lines = [f"**{header(comparison)}**", "", "Mean over categories:", ""]
    lines.append("| run | n | seeds | " + " | ".join(names) + " |")
    lines.append("|---|---:|---|" + "---:|" * len(names))
    for group in comparison.groups:
        cells = " | ".join(_cell(*group.stats[(MEAN, m)]) for m in names)
        lines.append(f"| {group.label} | {len(group.runs)} | {seed_list(group.seeds)} | {cells} |")
    lines += ["", "Per category:", "", "| run | category | " + " | ".join(names) + " |"]
    lines.append("|---|---|" + "---:|" * len(names))
    for group in comparison.groups:
        for row in comparison.rows:
            cells = " | ".join(_cell(*group.stats[(row, m)]) for m in names)
            shown = f"**{row}**" if row == MEAN else row
            lines.append(f"| {group.label} | {shown} | {cells} |")
    lines += ["", ABSENT_NOTE, *(f"\n{note}" for note in comparison.notes)]
    return "\n".join(lines) + "\n"


def _number(value: float) -> str:
    return "nan" if math.isnan(value) else f"{value:.4f}"


def to_csv(comparison: Comparison) -> str:
    """CSV, one row per group and category (and ``mean``): ``<metric>`` and ``<metric>_std``."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    columns = [c for m in comparison.metrics for c in (m, f"{m}_std")]
    writer.writerow(["protocol", "iou", "run", "n", "seeds", "category", *columns])
    for group in comparison.groups:
        for row in comparison.rows:
            values = [_number(v) for m in comparison.metrics for v in group.stats[(row, m)]]
            writer.writerow(
                [
                    comparison.protocol,
                    comparison.iou,
                    group.label,
                    len(group.runs),
                    seed_list(group.seeds),
                    row,
                    *values,
                ]
            )
    return buffer.getvalue()


def runs_csv(comparison: Comparison) -> str:
    """CSV of the individual runs behind the table (one row per run and category)."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(
        ["run", "seed", "artifact", "plugins", "torch_threads", "category", *comparison.metrics]
    )
    for group in comparison.groups:
        for run in group.runs:
            plugins = "; ".join(run.plugins)
            seed = "" if run.seed is None else run.seed
            threads = "" if run.torch_threads is None else run.torch_threads
            for row in comparison.rows:
                values = [_number(run.value(m, row)) for m in comparison.metrics]
                writer.writerow([group.label, seed, str(run.path), plugins, threads, row, *values])
    return buffer.getvalue()


def rich_tables(comparison: Comparison) -> list[Any]:
    """The terminal tables: mean over categories, then per category."""
    from rich.table import Table

    overview = Table(title=header(comparison), title_justify="left")
    for column in ("run", "n", "seeds"):
        overview.add_column(column, justify="right" if column == "n" else "left")
    for name in comparison.metrics:
        overview.add_column(name, justify="right")
    for group in comparison.groups:
        cells = [_cell(*group.stats[(MEAN, m)]) for m in comparison.metrics]
        overview.add_row(group.label, str(len(group.runs)), seed_list(group.seeds), *cells)
    caption = "\n".join((ABSENT_NOTE, *comparison.notes))
    detail = Table(
        title="per category", title_justify="left", caption=caption, caption_justify="left"
    )
    detail.add_column("run")
    detail.add_column("category")
    for name in comparison.metrics:
        detail.add_column(name, justify="right")
    for group in comparison.groups:
        for row in comparison.rows:
            cells = [_cell(*group.stats[(row, m)]) for m in comparison.metrics]
            detail.add_row(
                group.label,
                row,
                *cells,
                style="bold" if row == MEAN else None,
                end_section=row == MEAN,
            )
    return [overview, detail]


def write_comparison(comparison: Comparison, out_dir: str | Path) -> list[Path]:
    """Write ``compare.md``, ``compare.csv`` and ``compare_runs.csv`` into ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in (
        ("compare.md", to_markdown(comparison)),
        ("compare.csv", to_csv(comparison)),
        ("compare_runs.csv", runs_csv(comparison)),
    ):
        target = out_dir / name
        target.write_text(text, encoding="utf-8")
        written.append(target)
    return written
