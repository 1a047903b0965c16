"""``gce data synth``: generate a SynthCat dataset in the HouseCat6D layout (docs/synthcat.md).

Example::

    gce data synth --out data/synthcat --scenes 8 --frames-per-scene 20 \
        --instances-per-category 4 --heldout-per-category 2 --seed 0 --workers 2 \
        --difficulty moderate
"""

from __future__ import annotations

import argparse

from gce.config.components.difficulty import PRESETS
from gce.data.synthcat.shapes import CATEGORIES
from gce.data.synthcat.writer import generate
from gce.errors import UserError


def parse_size(text: str) -> tuple[int, int]:
    """Parse ``WxH`` (e.g. ``640x480``) into (width, height)."""
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise UserError(f"--size {text!r} is not WxH, e.g. --size 640x480.")
    return int(parts[0]), int(parts[1])


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``gce data synth`` arguments to ``parser``."""
    parser.add_argument("--out", required=True, help="dataset root to create")
    parser.add_argument("--scenes", type=int, default=4, help="training scenes (scene01 ...)")
    parser.add_argument("--frames-per-scene", type=int, default=10, help="frames per scene")
    parser.add_argument(
        "--instances-per-category", type=int, default=3, help="training instances per category"
    )
    parser.add_argument(
        "--heldout-per-category",
        type=int,
        default=1,
        help="held-out instances per category, used only by test scenes",
    )
    parser.add_argument("--seed", type=int, default=0, help="dataset seed")
    parser.add_argument("--size", default="640x480", help="image size WxH (default 640x480)")
    parser.add_argument(
        "--workers", type=int, default=0, help="worker processes (0 = render in this process)"
    )
    parser.add_argument(
        "--val-scenes",
        type=int,
        default=1,
        help="validation scenes: new scenes of training instances (default 1)",
    )
    parser.add_argument(
        "--val-heldout-per-category",
        type=int,
        default=0,
        help="instances per category seen only in the validation scenes (default 0: the "
        "validation scenes show training instances)",
    )
    parser.add_argument(
        "--test-scenes", type=int, default=1, help="test scenes of held-out instances (default 1)"
    )
    parser.add_argument(
        "--categories",
        default=None,
        help=f"comma-separated subset of {','.join(CATEGORIES)} (default all)",
    )
    parser.add_argument(
        "--objects-per-scene", default="4-7", help="min-max objects per scene (default 4-7)"
    )
    parser.add_argument(
        "--no-depth-noise",
        action="store_true",
        help="write exact depth (rounded to mm) without sensor noise and holes",
    )
    parser.add_argument(
        "--difficulty",
        choices=sorted(PRESETS),
        default="clean",
        help="partial-observation preset: clean (sensor noise only, the default), moderate "
        "(occluders, truncation, glass without depth, 1.5x noise) or hard; each label records "
        "every instance's visible fraction (visib_fract)",
    )
    parser.add_argument(
        "--force",
        action="store_true",
        help="replace a different dataset in --out (deletes its scene folders and models)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Generate the dataset described by ``args``; returns the exit code."""
    categories = None
    if args.categories:
        categories = [c.strip() for c in args.categories.split(",") if c.strip()]
    try:
        lo, hi = (int(v) for v in str(args.objects_per_scene).split("-"))
    except ValueError:
        raise UserError(
            f"--objects-per-scene {args.objects_per_scene!r} is not MIN-MAX, e.g. 4-7."
        ) from None
    summary = generate(
        args.out,
        scenes=args.scenes,
        frames_per_scene=args.frames_per_scene,
        instances_per_category=args.instances_per_category,
        heldout_per_category=args.heldout_per_category,
        seed=args.seed,
        size=parse_size(args.size),
        workers=args.workers,
        categories=categories,
        val_scenes=args.val_scenes,
        val_heldout_per_category=args.val_heldout_per_category,
        test_scenes=args.test_scenes,
        objects_per_scene=(lo, hi),
        depth_noise=not args.no_depth_noise,
        difficulty=args.difficulty,
        force=args.force,
        progress=not args.no_progress,
    )
    total = sum(summary.frames.values())
    if summary.skipped:
        print(f"{summary.root}: an identical SynthCat dataset is already complete; nothing to do.")
        return 0
    rate = total / summary.seconds if summary.seconds > 0 else float("inf")
    print(
        f"wrote {total} frames ({', '.join(f'{k} {v}' for k, v in summary.frames.items())}) "
        f"to {summary.root} in {summary.seconds:.1f} s ({rate:.2f} frames/s); "
        f"{len(summary.train_instances)} training and {len(summary.heldout_instances)} "
        "held-out instances."
    )
    return 0
