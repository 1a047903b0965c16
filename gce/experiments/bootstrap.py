"""Paired, scene-clustered bootstrap of the difference between two rows of ``gce compare``.

``gce compare RUNS --ci`` (``docs/experiments.md``). A row is a group of runs that differ only
in seed. For two rows A and B the bootstrap

1. reads every run's per-image result files (``<artifact>/results/**.pkl``, the files the
   pose stage's test wrote) and matches them once with the protocol
   (:func:`gce.metrics.matching.match_blocks`): per class, the ranked predictions with their
   image, TP flag per metric and visibility bin (:mod:`gce.metrics.visibility`), and the GTs
   with their image and bin -- the *match tables*;
2. draws ``resamples`` bootstrap samples of the test **scenes** (clusters: a scene's frames
   share objects and layout, so frames are not independent) with replacement; a sample gives
   every image a weight, the number of times its scene was drawn;
3. recomputes each run's mAP on every sample from its match table (a weighted AP: an image
   drawn k times counts k times, its predictions ranked where they stand in the protocol's
   order), the same sample for every run of both rows;
4. pairs the runs of A and B by seed value and takes, per sample, the mean over paired seeds
   of ``mAP(A, seed) - mAP(B, seed)``;
5. reports the full-data difference and the percentile interval of the sampled differences,
   overall and per visibility bin.

The bootstrap holds each row's networks fixed: it says how much the difference depends on the
test scenes drawn, not on training. Beside it every interval carries the paired seed
differences themselves (full data) and the half-width of their Student t interval at the same
level, ``t(n-1) * sd / sqrt(n)``, which is what training randomness adds (NaN for one seed).

The mean over classes of a resample is over the classes that have GT in it (as the
visibility breakdown's); on the full data it equals the protocol's mean whenever every class has
GT. The weighted AP uses float64 recall, so it may differ from the protocol's float32-recall AP
in the 7th digit. Re-matching is never needed: a resample only reweights images, and matching
happens inside an image.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gce.errors import UserError
from gce.experiments.compare import Comparison, GroupStats, seed_list
from gce.metrics import matching
from gce.metrics.evaluate import pose_metric_name
from gce.metrics.protocols import IOU_POSE_THRESHOLD, get_protocol
from gce.metrics.results_io import find_result_files, load_result
from gce.metrics.visibility import (
    DEFAULT_BINS,
    KEY_STRIDE,
    bin_labels,
    check_edges,
    gt_visibility,
    key_bins,
)

RESULTS_DIR = "results"
OVERALL = "all"
"""The bin label of the unbinned metric."""


def parse_metric(name: str) -> tuple[str, float | tuple[float, float]]:
    """``IoU50`` → ("iou", 0.5); ``10deg5cm`` → ("pose", (10.0, 5.0)).

    Raises:
        UserError: Neither form.
    """
    if name.startswith("IoU") and name[3:].isdigit():
        return "iou", int(name[3:]) / 100.0
    if "deg" in name and name.endswith("cm"):
        degrees, _, shift = name[:-2].partition("deg")
        try:
            pair = (float(degrees), float(shift))
        except ValueError:
            pair = None
        if pair is not None and pose_metric_name(*pair) == name:
            return "pose", pair
    raise UserError(
        f"--ci cannot bootstrap metric '{name}': use IoU<percent> (IoU50) or <deg>deg<cm>cm "
        "(10deg5cm) columns."
    )


@dataclasses.dataclass
class _Ranked:
    """One class's ranked predictions of one kind (IoU or pose) and their GTs."""

    image: np.ndarray  # (N,) image index of each prediction, in the protocol's order
    tp: np.ndarray  # (M, N) bool, per metric of this kind
    owner_bin: np.ndarray  # (M, N) bin the prediction is charged to (-1: every bin)
    gt_image: np.ndarray  # (G,) image of each GT
    gt_bin: np.ndarray  # (G,) bin of each GT (-1: unknown)


@dataclasses.dataclass
class MatchTable:
    """Everything a resample needs to recompute one run's metrics.

    Attributes:
        path: The run's results folder.
        images: Image keys (result file paths relative to the folder, without ``.pkl``).
        metrics: Metric names, in column order.
        kinds: ``"iou"`` or ``"pose"`` per metric.
        rows: Row of each metric within its kind's TP arrays.
        iou: Per class, the IoU-matched predictions.
        pose: Per class, the pose candidates (IoU-0.1 matched) and their GTs.
        edges: Visibility bin edges, or None when the results carry no visibility.
        absent: Why there is no visibility breakdown (None when there is one).
    """

    path: Path
    images: tuple[str, ...]
    metrics: tuple[str, ...]
    kinds: tuple[str, ...]
    rows: tuple[int, ...]
    iou: list[_Ranked]
    pose: list[_Ranked]
    edges: tuple[float, ...] | None
    absent: str | None

    def bins(self) -> list[str]:
        """``all`` then the visibility bin labels (when available)."""
        return [OVERALL, *(bin_labels(self.edges) if self.edges is not None else [])]

    def values(self, weights: np.ndarray) -> dict[tuple[str, str], np.ndarray]:
        """Mean AP (percent) per (bin, metric) for each weighting.

        Args:
            weights: (B, I) non-negative image weights (ones: the full data).

        Returns:
            ``{(bin label, metric): (B,) mean over classes with GT}``; NaN where no class has.
        """
        labels = self.bins()
        sums = {(label, m): np.zeros(weights.shape[0]) for label in labels for m in self.metrics}
        counts = {key: np.zeros(weights.shape[0]) for key in sums}
        for kind, per_class in (("iou", self.iou), ("pose", self.pose)):
            chosen = [(m, name) for m, name in enumerate(self.metrics) if self.kinds[m] == kind]
            if not chosen:
                continue
            rows = [self.rows[m] for m, _ in chosen]
            for ranked in per_class:
                w = weights[:, ranked.image]  # (B, N), shared by every metric and bin
                for b, label in enumerate(labels):
                    aps = _weighted_aps(ranked, rows, b - 1, weights, w)
                    for (_, name), ap in zip(chosen, aps, strict=True):
                        counted = ~np.isnan(ap)
                        sums[(label, name)] += np.where(counted, ap, 0.0)
                        counts[(label, name)] += counted
        with np.errstate(invalid="ignore", divide="ignore"):
            return {key: 100.0 * sums[key] / counts[key] for key in sums}


def _weighted_aps(
    ranked: _Ranked, rows: Sequence[int], bin_index: int, weights: np.ndarray, w: np.ndarray
) -> list[np.ndarray]:
    """(B,) AP of one class per metric row, in one bin (-1: all), under image weights.

    With image weights an image drawn k times counts k times; its predictions keep their
    place in the ranking, so the k copies of a prediction are adjacent and the AP equals that
    of the expanded list. Only TP positions are evaluated: the precision envelope at a TP is
    the largest precision at a TP at or after it (precision falls at every FP).

    Returns:
        One (B,) array per row; NaN where the class has no GT in the bin.
    """
    gt_in = np.ones(ranked.gt_image.shape, bool) if bin_index < 0 else ranked.gt_bin == bin_index
    num_gt = weights[:, ranked.gt_image[gt_in]].sum(axis=1)
    has_gt = num_gt > 0
    if not has_gt.any():
        return [np.full(weights.shape[0], np.nan) for _ in rows]
    seen_cache: dict[bytes, np.ndarray] = {}
    out = []
    for row in rows:
        if bin_index < 0:
            keep = np.ones(ranked.image.shape, dtype=bool)
        else:
            owner = ranked.owner_bin[row]
            keep = (owner == bin_index) | (owner < 0)  # -1: charged to no GT, every bin
        hits_at = np.flatnonzero(ranked.tp[row] & keep)
        ap = np.where(has_gt, 0.0, np.nan)
        if hits_at.size:
            key = keep.tobytes()
            if key not in seen_cache:
                seen_cache[key] = np.cumsum(w * keep, axis=1)
            seen = seen_cache[key][:, hits_at]
            w_hit = w[:, hits_at]
            hits = np.cumsum(w_hit, axis=1)
            precision = np.divide(hits, seen, out=np.zeros(hits.shape), where=seen > 0)
            envelope = np.maximum.accumulate(precision[:, ::-1], axis=1)[:, ::-1]
            with np.errstate(invalid="ignore", divide="ignore"):
                total = (w_hit * envelope).sum(axis=1) / num_gt
            ap = np.where(has_gt, total, np.nan)
        out.append(ap)
    return out


def _ranked(
    tp: np.ndarray,
    owner: np.ndarray,
    scores: np.ndarray,
    keys: np.ndarray,
    gt_keys: np.ndarray,
    visib: Sequence[np.ndarray] | None,
    edges: tuple[float, ...] | None,
) -> _Ranked:
    order = matching.score_order(scores, keys, "reference")
    owners = owner[:, order]
    if visib is None or edges is None:
        owner_bin = np.full(owners.shape, -1, dtype=np.int64)
        gt_bin = np.full(gt_keys.shape, -1, dtype=np.int64)
    else:
        owner_bin = key_bins(owners, visib, edges)
        gt_bin = key_bins(gt_keys, visib, edges)
    return _Ranked(
        image=(keys[order] // KEY_STRIDE).astype(np.int64),
        tp=tp[:, order],
        owner_bin=owner_bin,
        gt_image=(gt_keys // KEY_STRIDE).astype(np.int64),
        gt_bin=gt_bin,
    )


def match_table(
    results_dir: str | Path,
    protocol: str,
    iou: str,
    metrics: Sequence[str],
    edges: Sequence[float] | None = DEFAULT_BINS,
) -> MatchTable:
    """Match one run's result files once and keep what the resamples need.

    Args:
        results_dir: The run's results folder.
        protocol: Protocol name.
        iou: IoU variant (the one the run's table used).
        metrics: Metric names (``IoU50``, ``10deg5cm``, ...).
        edges: Visibility bin edges (None: no breakdown).

    Raises:
        UserError: Missing folder, unreadable files or an unknown metric form.
    """
    folder = Path(results_dir)
    protocol_obj = get_protocol(protocol)
    files = find_result_files(folder)
    results = [load_result(f, len(protocol_obj.classes)) for f in files]
    images = tuple(
        f.relative_to(folder).with_suffix("").as_posix() if folder.is_dir() else f.stem
        for f in files
    )
    parsed = [parse_metric(m) for m in metrics]
    iou_names = [float(t) for k, t in parsed if k == "iou" and isinstance(t, float)]
    pose_names = [t for k, t in parsed if k == "pose" and isinstance(t, tuple)]
    taus: list[float] = list(dict.fromkeys([*iou_names, IOU_POSE_THRESHOLD]))
    pairs: list[tuple[float, float]] = list(dict.fromkeys(pose_names)) or [(360.0, 100.0)]
    rows = tuple(taus.index(t) if isinstance(t, float) else pairs.index(t) for _, t in parsed)
    blocks = matching.build_blocks(results, protocol_obj, [iou])
    per_class = matching.match_blocks(
        blocks, len(protocol_obj.classes), iou, taus, pairs, "reference", KEY_STRIDE
    )
    visib: list[np.ndarray] | None = None
    absent: str | None = "no visibility bins asked for"
    chosen: tuple[float, ...] | None = None
    if edges is not None:
        visib, absent = gt_visibility(results)
        chosen = check_edges(edges) if visib is not None else None
    return MatchTable(
        path=folder,
        images=images,
        metrics=tuple(metrics),
        kinds=tuple(k for k, _ in parsed),
        rows=rows,
        iou=[
            _ranked(m.iou_tp, m.iou_owner, m.scores, m.keys, m.gt_keys, visib, chosen)
            for m in per_class
        ],
        pose=[
            _ranked(
                m.pose_tp, m.pose_owner, m.pose_scores, m.pose_keys, m.pose_gt_keys, visib, chosen
            )
            for m in per_class
        ],
        edges=chosen,
        absent=absent,
    )


def scene_clusters(images: Sequence[str]) -> tuple[np.ndarray, list[str]]:
    """Cluster index of each image: its folder (the scene), or the image itself at the top."""
    names = [key.rsplit("/", 1)[0] if "/" in key else key for key in images]
    scenes = list(dict.fromkeys(names))
    index = {s: k for k, s in enumerate(scenes)}
    return np.array([index[n] for n in names], dtype=np.int64), scenes


@dataclasses.dataclass(frozen=True)
class Interval:
    """A bootstrapped difference A − B (AP points).

    Attributes:
        estimate: Full-data difference (mean over paired seeds).
        low: Lower percentile bound.
        high: Upper percentile bound.
        a: Full-data value of A (mean over paired seeds).
        b: Full-data value of B.
        seed_differences: Full-data A − B of each paired seed, in the result's seed order.
        seed_half_width: Half-width of the paired t interval of ``seed_differences`` at the
            result's level (NaN with fewer than two finite differences).
    """

    estimate: float
    low: float
    high: float
    a: float
    b: float
    seed_differences: tuple[float, ...] = ()
    seed_half_width: float = math.nan


@dataclasses.dataclass
class BootstrapResult:
    """The intervals of one pair of rows.

    Attributes:
        a: Label of row A.
        b: Label of row B.
        seeds: The paired seed values.
        resamples: Number of bootstrap samples.
        level: Confidence level of the percentile interval.
        scenes: Number of test scenes (clusters) resampled.
        images: Number of test images.
        intervals: ``(bin, metric) -> Interval``; bin ``all`` is the unbinned metric.
        absent: Why the per-bin intervals are missing (None when present).
    """

    a: str
    b: str
    seeds: tuple[Any, ...]
    resamples: int
    level: float
    scenes: int
    images: int
    intervals: dict[tuple[str, str], Interval]
    absent: str | None = None

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict (NaN as None)."""

        def number(v: float) -> float | None:
            return None if math.isnan(v) else v

        return {
            "a": self.a,
            "b": self.b,
            "seeds": list(self.seeds),
            "resamples": self.resamples,
            "level": self.level,
            "scenes": self.scenes,
            "images": self.images,
            "absent": self.absent,
            "intervals": [
                {
                    "bin": k[0],
                    "metric": k[1],
                    **{f: number(getattr(v, f)) for f in ("estimate", "low", "high", "a", "b")},
                    "seed_differences": [number(d) for d in v.seed_differences],
                    "seed_half_width": number(v.seed_half_width),
                }
                for k, v in self.intervals.items()
            ],
        }


def seed_half_width(differences: Sequence[float], level: float = 0.95) -> float:
    """Half-width of the Student t interval of the mean of paired seed differences.

    ``t_{(1 + level) / 2}(n - 1) * sd / sqrt(n)`` over the finite differences, sample std
    (n − 1); NaN with fewer than two.
    """
    from scipy.stats import t as student_t

    finite = np.asarray([d for d in differences if not math.isnan(d)], dtype=float)
    if finite.size < 2:
        return math.nan
    quantile = float(student_t.ppf((1.0 + level) / 2.0, finite.size - 1))
    return quantile * float(finite.std(ddof=1)) / math.sqrt(finite.size)


def bootstrap_difference(
    rows_a: Mapping[Any, MatchTable],
    rows_b: Mapping[Any, MatchTable],
    *,
    labels: tuple[str, str] = ("A", "B"),
    resamples: int = 1000,
    level: float = 0.95,
    seed: int = 0,
    chunk: int = 250,
) -> BootstrapResult:
    """Paired, scene-clustered percentile bootstrap of mAP(A) − mAP(B).

    Args:
        rows_a: Seed value → match table of row A's run.
        rows_b: Seed value → match table of row B's run.
        labels: Row labels, for the result.
        resamples: Bootstrap samples (at least 1,000 for a 95 % interval).
        level: Confidence level (0.95: the 2.5 and 97.5 percentiles).
        seed: Seed of the resampling generator.
        chunk: Samples evaluated at once (bounds memory: chunk × predictions floats).

    Raises:
        UserError: No common seed, runs scored on different test images or metrics, or bad
            resampling options.
    """
    if resamples < 1:
        raise UserError(f"--resamples {resamples}: must be >= 1 (use >= 1000 for a 95 % CI).")
    if not 0 < level < 1:
        raise UserError(f"--ci-level {level}: must lie strictly between 0 and 1, e.g. 0.95.")
    seeds = [s for s in rows_a if s in rows_b]
    if not seeds:
        raise UserError(
            f"rows '{labels[0]}' (seeds {list(rows_a)}) and '{labels[1]}' (seeds {list(rows_b)}) "
            "share no seed value, so their runs cannot be paired. Run both with the same seeds."
        )
    seeds.sort(key=lambda s: (s is None, str(s)))
    tables = [rows_a[s] for s in seeds] + [rows_b[s] for s in seeds]
    first = tables[0]
    for table in tables[1:]:
        if table.images != first.images:
            raise UserError(
                f"{table.path} and {first.path} hold results for different test images "
                f"({len(table.images)} vs {len(first.images)} files): a paired bootstrap needs "
                "one test set. Compare runs evaluated on the same data."
            )
        if table.metrics != first.metrics:
            raise UserError("internal: the match tables were built for different metrics.")
    clusters, scenes = scene_clusters(first.images)
    with_bins = all(t.edges is not None for t in tables) and len({t.edges for t in tables}) == 1
    absent = None if with_bins else next((t.absent for t in tables if t.absent), None)
    if not with_bins:
        for t in tables:
            t.edges = None
    rng = np.random.default_rng(seed)
    full = np.ones((1, len(first.images)))
    point = [t.values(full) for t in tables]
    keys = list(point[0])
    n = len(seeds)
    samples: dict[tuple[str, str], list[np.ndarray]] = {k: [] for k in keys}
    for start in range(0, resamples, chunk):
        size = min(chunk, resamples - start)
        counts = rng.multinomial(len(scenes), np.full(len(scenes), 1.0 / len(scenes)), size=size)
        weights = counts[:, clusters].astype(np.float64)
        values = [t.values(weights) for t in tables]
        for k in keys:
            diff = np.mean([values[i][k] - values[n + i][k] for i in range(n)], axis=0)
            samples[k].append(diff)
    tail = 100.0 * (1.0 - level) / 2.0
    intervals = {}
    for k in keys:
        drawn = np.concatenate(samples[k])
        finite = drawn[~np.isnan(drawn)]
        low, high = (
            (float(np.percentile(finite, tail)), float(np.percentile(finite, 100.0 - tail)))
            if finite.size
            else (math.nan, math.nan)
        )
        a = float(np.mean([point[i][k][0] for i in range(n)]))
        b = float(np.mean([point[n + i][k][0] for i in range(n)]))
        per_seed = tuple(float(point[i][k][0] - point[n + i][k][0]) for i in range(n))
        intervals[k] = Interval(
            estimate=a - b,
            low=low,
            high=high,
            a=a,
            b=b,
            seed_differences=per_seed,
            seed_half_width=seed_half_width(per_seed, level),
        )
    return BootstrapResult(
        a=labels[0],
        b=labels[1],
        seeds=tuple(seeds),
        resamples=int(resamples),
        level=float(level),
        scenes=len(scenes),
        images=len(first.images),
        intervals=intervals,
        absent=absent,
    )


# ----------------------------------------------------------------------------- gce compare --ci


def bootstrap_comparison(
    comparison: Comparison,
    baseline: str | None = None,
    *,
    resamples: int = 1000,
    level: float = 0.95,
    seed: int = 0,
    edges: Sequence[float] | None = DEFAULT_BINS,
) -> list[BootstrapResult]:
    """Bootstrap every row of a comparison against the baseline row (default the first).

    Each run's results are read from ``<artifact>/results`` and matched once.

    Raises:
        UserError: Fewer than two rows, an unknown baseline, a run without result files, or
            a row with two runs of one seed.
    """
    groups = list(comparison.groups)
    if len(groups) < 2:
        raise UserError(
            "--ci compares rows, but all runs form one row (they differ only in seed). Pass "
            "runs of at least two configurations."
        )
    labels = [g.label for g in groups]
    if baseline is None:
        base = groups[0]
    elif baseline in labels:
        base = groups[labels.index(baseline)]
    else:
        raise UserError(f"--baseline '{baseline}' is not a row; rows: {', '.join(labels)}.")
    cache: dict[Path, MatchTable] = {}

    def tables(group: GroupStats) -> dict[Any, MatchTable]:
        out: dict[Any, MatchTable] = {}
        for run in group.runs:
            if run.seed in out:
                raise UserError(
                    f"row '{group.label}' holds two runs of seed {run.seed} ({out[run.seed].path}"
                    f" and {run.path}): seeds pair runs, so each seed may appear once per row."
                )
            folder = run.path / RESULTS_DIR
            if not folder.is_dir():
                raise UserError(
                    f"{run.path}: no {RESULTS_DIR}/ folder of per-image result files, which "
                    "--ci resamples. Re-test the run (`gce test RECIPE`) to write them."
                )
            if folder not in cache:
                cache[folder] = match_table(
                    folder, comparison.protocol, comparison.iou, comparison.metrics, edges
                )
            out[run.seed] = cache[folder]
        return out

    base_tables = tables(base)
    results = []
    for group in groups:
        if group is base:
            continue
        results.append(
            bootstrap_difference(
                tables(group),
                base_tables,
                labels=(group.label, base.label),
                resamples=resamples,
                level=level,
                seed=seed,
            )
        )
    return results


def _cell(interval: Interval) -> str:
    if math.isnan(interval.estimate):
        return "nan"
    text = f"{interval.estimate:+.1f} [{interval.low:+.1f}, {interval.high:+.1f}]"
    if not math.isnan(interval.seed_half_width):
        text += f" ±{interval.seed_half_width:.1f}"
    return text


def ci_header(result: BootstrapResult) -> str:
    """One line: what the cells hold."""
    seeds = seed_list(result.seeds)
    return (
        f"{result.a} − {result.b}: mean AP difference in points over paired seeds {seeds}, "
        f"[{100 * result.level:g} % percentile interval, {result.resamples} scene-clustered "
        f"bootstrap resamples of {result.scenes} scenes / {result.images} images]"
        + (
            f"; ±: half-width of the {100 * result.level:g} % paired t interval of the "
            f"{len(result.seeds)} seed differences"
            if len(result.seeds) > 1
            else ""
        )
    )


def _bins(result: BootstrapResult, metrics: Sequence[str]) -> list[str]:
    return list(dict.fromkeys(k[0] for k in result.intervals if k[1] == metrics[0]))


def ci_markdown(results: Sequence[BootstrapResult], metrics: Sequence[str]) -> str:
    """The intervals as Markdown: one table per compared row, one line per bin."""
    lines: list[str] = []
    for result in results:
        lines += [f"**{ci_header(result)}**", ""]
        lines.append("| visible | " + " | ".join(metrics) + " |")
        lines.append("|---|" + "---:|" * len(metrics))
        for label in _bins(result, metrics):
            cells = " | ".join(_cell(result.intervals[(label, m)]) for m in metrics)
            lines.append(f"| {label} | {cells} |")
        if len(result.seeds) > 1:
            per_seed = "; ".join(
                f"{m} "
                + " / ".join(f"{d:+.1f}" for d in result.intervals[(OVERALL, m)].seed_differences)
                for m in metrics
            )
            lines += ["", f"Seed differences ({seed_list(result.seeds)}), all objects: {per_seed}."]
        if result.absent:
            lines += ["", f"No per-visibility intervals: {result.absent}"]
        lines.append("")
    return "\n".join(lines)


def rich_ci_tables(results: Sequence[BootstrapResult], metrics: Sequence[str]) -> list[Any]:
    """The terminal tables of the intervals."""
    from rich.table import Table

    out = []
    for result in results:
        table = Table(title=ci_header(result), title_justify="left")
        table.add_column("visible")
        for name in metrics:
            table.add_column(name, justify="right")
        for label in _bins(result, metrics):
            table.add_row(label, *[_cell(result.intervals[(label, m)]) for m in metrics])
        if result.absent:
            table.caption = f"no per-visibility intervals: {result.absent}"
        out.append(table)
    return out


__all__ = [
    "OVERALL",
    "RESULTS_DIR",
    "BootstrapResult",
    "Interval",
    "MatchTable",
    "bootstrap_comparison",
    "bootstrap_difference",
    "ci_header",
    "ci_markdown",
    "match_table",
    "parse_metric",
    "rich_ci_tables",
    "scene_clusters",
    "seed_half_width",
]
