"""The ``gce data check | show | stats`` sub-verbs (docs/datasets.md).

- ``gce data check ROOT --format housecat6d|nocs [--deep]``: validate a layout; print every
  kind of problem with its count and example paths; exit 1 when anything is wrong. ``--deep``
  also reads every frame once as training does (:mod:`gce.data.frame_check`).
- ``gce data show ROOT [--format F] [--split test] [--index i] --out img.png``: draw the GT 3D
  boxes and axes of frame ``i`` on its RGB image.
- ``gce data stats ROOT [--format F]``: frames, objects and instances per category and split.

Each sub-verb is an ``add_*_arguments(parser)`` / ``run_*(args) -> int`` pair for the CLI.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2

from gce.data.datamodules import DataConfig, make_reader
from gce.data.reader import DatasetReader
from gce.data.records import read_rgb
from gce.errors import UserError
from gce.viz.overlays import draw_pose

__all__ = [
    "add_check_arguments",
    "add_show_arguments",
    "add_stats_arguments",
    "run_check",
    "run_show",
    "run_stats",
]


def _add_common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("root", type=Path, help="dataset root folder")
    parser.add_argument(
        "--format",
        choices=("housecat6d", "nocs"),
        default="housecat6d",
        help="dataset layout (SynthCat is housecat6d; default: housecat6d)",
    )
    parser.add_argument(
        "--source",
        choices=("real", "camera", "camera+real"),
        default="real",
        help="NOCS only: REAL275 (real), CAMERA25 (camera) or REAL275 frames with both "
        "sources' training models (camera+real)",
    )


def _reader(args: argparse.Namespace) -> DatasetReader:
    return make_reader(DataConfig(root=str(args.root), format=args.format, source=args.source))


def add_check_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``gce data check``."""
    _add_common(parser)
    parser.add_argument(
        "--deep",
        action="store_true",
        help="also read every frame once as training does (dtypes, sizes, intrinsics, mask ids "
        "against labels, depth range) and list every problem with its file",
    )
    parser.add_argument(
        "--split",
        action="append",
        choices=("train", "val", "test"),
        help="with --deep: read only this split (repeatable; default: every split)",
    )
    parser.add_argument(
        "--examples", type=int, default=3, help="files listed per kind of problem (default 3)"
    )


def run_check(args: argparse.Namespace) -> int:
    """Validate the layout (and with ``--deep`` every frame); 0 when clean, 1 on problems."""
    if args.examples < 1:
        raise UserError(f"--examples {args.examples}: must be >= 1.")
    reader = _reader(args)
    if args.deep:
        from gce.data.frame_check import deep_check

        def progress(split: str, done: int, total: int) -> None:
            sys.stderr.write(f"\r  read {done}/{total} {split} frames")
            if done == total:
                sys.stderr.write("\n")

        report = deep_check(reader, args.split, progress=progress, max_examples=args.examples)
    else:
        report = reader.check()
        report.max_examples = args.examples
    checked = ", ".join(f"{n} {what}" for what, n in report.checked.items()) or "nothing"
    print(f"checked {args.root} as {args.format}: {checked}")
    if report.ok:
        print("OK: no problems found")
        return 0
    total = sum(report.counts.values())
    print(f"{total} problem(s):")
    for kind, count in sorted(report.counts.items()):
        print(f"  {count:6d}  {kind}")
        for example in report.examples[kind]:
            print(f"          e.g. {example}")
    return 1


def add_show_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``gce data show``."""
    _add_common(parser)
    parser.add_argument("--split", default="test", help="split to pick the frame from")
    parser.add_argument("--index", type=int, default=0, help="frame index within the split")
    parser.add_argument("--out", type=Path, required=True, help="output PNG")
    parser.add_argument("--force", action="store_true", help="replace --out if it exists")


def run_show(args: argparse.Namespace) -> int:
    """Draw the GT boxes and axes of one frame and write the image."""
    from gce.commands.outputs import claim_file

    claim_file(args.out, args.force)
    reader = _reader(args)
    frames = reader.frames(args.split)
    if not frames:
        raise UserError(f"{args.root}: the {args.split} split has no frames.")
    if not 0 <= args.index < len(frames):
        raise UserError(
            f"--index {args.index} is out of range: the {args.split} split has {len(frames)} "
            f"frames (0..{len(frames) - 1})."
        )
    record = reader.load_labels(frames[args.index])
    image = read_rgb(record.rgb_path)
    for inst in record.gt or []:
        name = reader.categories[inst.category]
        draw_pose(image, record.intrinsics, inst.rotation, inst.translation, inst.size, label=name)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(args.out), image[:, :, ::-1]):
        raise UserError(f"{args.out}: cannot write the image (check the folder and extension).")
    print(f"{record.key}: {len(record.gt or [])} GT object(s) drawn -> {args.out}")
    return 0


def add_stats_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``gce data stats``."""
    _add_common(parser)


def run_stats(args: argparse.Namespace) -> int:
    """Print frames / objects / instances per category and split."""
    reader = _reader(args)
    stats = reader.stats()
    print(f"{'split':<6} {'category':<10} {'frames':>7} {'objects':>8} {'instances':>9}")
    for split, per_cat in stats.items():
        for name in reader.categories:
            if name in per_cat:
                entry = per_cat[name]
                print(
                    f"{split:<6} {name:<10} {entry['frames']:>7} {entry['objects']:>8} "
                    f"{entry['instances']:>9}"
                )
        frames = len(reader.frames(split)) if reader.frames_exist(split) else 0
        print(f"{split:<6} {'(all)':<10} {frames:>7}")
    return 0
