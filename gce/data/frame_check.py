"""Reading every frame before training does: ``gce data check --deep`` and the pre-flight check.

A layout check (:meth:`DatasetReader.check`) sees that files exist and labels parse. A frame can
still fail when it is read: 8-bit depth, images of different sizes, intrinsics of another
resolution, a mask whose ids no label names. Training finds such a frame when it first draws
it — for the test split, after the whole training run. Two checks read frames with the code
training uses (:func:`gce.data.sample.load_frame`, the reader's ``load_labels``):

- :func:`deep_check` reads every frame of every split once and reports every problem with its
  file, plus what only shows in the pixels: all-zero or implausible depth, labelled objects
  without mask pixels, NOCS test frames without their ``segmentation_results``;
- :func:`preflight` reads the first frame of every scene of the splits a run will read, and
  stops the run before its first stage trains (``gce fit``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence

import numpy as np

from gce.data.reader import DatasetReader
from gce.data.records import CheckReport, FrameRecord
from gce.data.sample import LoadedFrame, SampleConfig, load_frame
from gce.errors import DataError, UserError

__all__ = ["check_frame", "deep_check", "preflight"]

MAX_DEPTH_MM = 20_000
"""Depth beyond 20 m is no indoor RGB-D sensor's: the image is probably not in millimetres."""


def _sample_config(reader: DatasetReader) -> SampleConfig:
    extras = tuple(getattr(reader, "extra_channels", ()))
    return SampleConfig(fill_depth=False, extra_channels=extras)


def check_frame(
    reader: DatasetReader, record: FrameRecord, report: CheckReport, deep: bool = True
) -> None:
    """Read one frame as training does and record its problems in ``report``.

    Args:
        reader: The dataset reader.
        record: The frame (labels not loaded yet).
        report: Where problems are recorded, with the frame's file.
        deep: Also check what only shows in the pixels (depth range, mask ids).
    """
    report.count(f"{record.split} frames read")
    try:
        reader.load_labels(record)
    except UserError as error:
        report.add("bad labels", record.key, str(error))
        return
    if record.mask_kind == "stack" and not record.mask_path.is_file():
        report.add("missing segmentation results", record.mask_path)
        return
    try:
        frame = load_frame(record, _sample_config(reader))
    except UserError as error:
        report.add("unreadable frame", record.key, str(error))
        return
    fx, fy = record.intrinsics.fx, record.intrinsics.fy
    if not (np.isfinite([fx, fy]).all() and min(fx, fy) > 0):
        report.add("bad intrinsics", record.key, f"fx, fy = {fx:g}, {fy:g}: must be > 0")
    if deep:
        _check_pixels(frame, report)


def _check_pixels(frame: LoadedFrame, report: CheckReport) -> None:
    record, depth = frame.record, frame.depth_mm
    valid = depth > 0
    if not valid.any():
        report.add("all-zero depth", record.depth_path, "no pixel has a depth measurement")
        return
    deepest = float(depth[valid].max())
    if deepest > MAX_DEPTH_MM:
        report.add(
            "implausible depth",
            record.depth_path,
            f"up to {deepest / 1000:.1f} m; depth images hold millimetres (indoor: < 20 m)",
        )
    objects = [inst for inst in record.instances or [] if inst.mask_value >= 0]
    if not objects:  # the objects samples are built for: GT, or the detections at NOCS test
        return
    seen = [_pixels(frame, inst.mask_value) for inst in objects]
    if not any(count for count, _ in seen):
        ids = sorted({inst.mask_value for inst in objects})
        report.add(
            "labelled objects without mask pixels",
            record.mask_path,
            f"none of the label ids {ids} occurs in the mask",
        )
    elif not any(with_depth for _, with_depth in seen):
        report.add(
            "objects without depth", record.key, "no labelled object has depth inside its mask"
        )


def _pixels(frame: LoadedFrame, value: int) -> tuple[int, int]:
    """Mask pixels of an object, and those of them with depth."""
    if frame.record.mask_kind == "stack":
        if not 0 <= value < frame.mask.shape[2]:
            return 0, 0
        mask = frame.mask[:, :, value]
    else:
        mask = frame.mask == value
    return int(mask.sum()), int((mask & (frame.depth_mm > 0)).sum())


def _splits(reader: DatasetReader, splits: Iterable[str] | None) -> list[str]:
    wanted = list(reader.splits if splits is None else splits)
    return [s for s in dict.fromkeys(wanted) if s in reader.splits and reader.frames_exist(s)]


def deep_check(
    reader: DatasetReader,
    splits: Iterable[str] | None = None,
    progress: Callable[[str, int, int], None] | None = None,
    max_examples: int = 3,
) -> CheckReport:
    """The layout check, then every frame of every split read once (see the module doc).

    Args:
        reader: The dataset reader.
        splits: Splits to read (default: all the reader serves).
        progress: Called as ``progress(split, done, total)`` every 100 frames.
        max_examples: Files listed per kind of problem.
    """
    report = reader.check()
    report.max_examples = max_examples
    gaps = getattr(reader, "frames_without_segmentation", None)
    for frame in gaps() if gaps is not None else []:
        report.add("test frame without segmentation_results", frame, "left out of the test")
    for split in _splits(reader, splits):
        frames = reader.frames(split)
        for done, record in enumerate(frames, 1):
            check_frame(reader, record, report, deep=True)
            if progress is not None and (done % 100 == 0 or done == len(frames)):
                progress(split, done, len(frames))
    return report


def preflight(reader: DatasetReader, splits: Sequence[str], skip_bad: bool = False) -> None:
    """Read the first frame of every scene of ``splits``; stop on a problem, naming it.

    Cheap (one frame per scene) and run before the first stage trains, so a problem that
    would stop the run later (8-bit depth in the test scenes) stops it now.

    Args:
        reader: The dataset reader.
        splits: The splits the run will read.
        skip_bad: The recipe's ``data.skip_bad``: then only a split whose every checked frame
            is bad stops the run (the others would be skipped and counted).

    Raises:
        DataError: Naming the problems found, their files and ``gce data check --deep``.
    """
    problems: list[str] = []
    for split in _splits(reader, splits):
        firsts: dict[str, FrameRecord] = {}
        for record in reader.frames(split):
            firsts.setdefault(record.key.rsplit("/", 1)[0], record)
        report = CheckReport(max_examples=3)
        for record in firsts.values():
            check_frame(reader, record, report, deep=False)
        bad = sum(report.counts.values())
        if bad and (not skip_bad or bad == len(firsts)):
            for examples in report.examples.values():
                problems.extend(f"[{split}] {example}" for example in examples)
    if problems:
        shown = "\n".join(f"  - {p}" for p in problems[:6])
        more = f"\n  (and {len(problems) - 6} more)" if len(problems) > 6 else ""
        raise DataError(
            f"{reader.root}: frames the run would read are unusable (checked the first frame of "
            f"every scene before training):\n{shown}{more}\nFix or remove them; "
            f"`gce data check {reader.root} --deep` reads every frame and lists every problem."
        )
