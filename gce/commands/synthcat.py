"""``gce data synth``: generate a SynthCat dataset in the HouseCat6D layout (docs/synthcat.md).

Example::

    gce data synth --out data/synthcat --scenes 8 --frames-per-scene 20 \
        --instances-per-category 4 --heldout-per-category 2 --seed 0 --workers 2 \
        --difficulty moderate
    gce data synth --recipe recipes/synthcat.yaml data.generate.test_scenes=40

With ``--recipe`` the dataset is the recipe's ``data.generate`` section written to its
``data.root`` -- the same files ``gce fit RECIPE`` would generate -- and the generation options
(``--scenes`` ...) are refused: set them as recipe overrides, so the two cannot disagree.
"""

from __future__ import annotations

import argparse

from gce.config.components.difficulty import PRESETS
from gce.data.synthcat.shapes import CATEGORIES
from gce.data.synthcat.writer import GenerationSummary, generate
from gce.errors import UserError


def parse_size(text: str) -> tuple[int, int]:
    """Parse ``WxH`` (e.g. ``640x480``) into (width, height)."""
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise UserError(f"--size {text!r} is not WxH, e.g. --size 640x480.")
    return int(parts[0]), int(parts[1])


# generation options and their defaults; --recipe takes them from the recipe instead, so the
# parser leaves them unset (SUPPRESS) to tell a given option from a default
GENERATION_OPTIONS = {
    "scenes": 4,
    "frames_per_scene": 10,
    "instances_per_category": 3,
    "heldout_per_category": 1,
    "seed": 0,
    "size": "640x480",
    "workers": 0,
    "val_scenes": 1,
    "val_heldout_per_category": 0,
    "test_scenes": 1,
    "categories": None,
    "objects_per_scene": "4-7",
    "no_depth_noise": False,
    "difficulty": "clean",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``gce data synth`` arguments to ``parser``."""
    parser.add_argument("--out", help="dataset root to create (required without --recipe)")
    parser.add_argument(
        "--recipe",
        help="generate the recipe's data.generate into its data.root, as `gce fit` would",
    )
    parser.add_argument(
        "overrides", nargs="*", help="recipe overrides (key=value), only with --recipe"
    )
    parser.add_argument(
        "--scenes",
        type=int,
        default=argparse.SUPPRESS,
        help="training scenes (scene01 ...; default 4)",
    )
    parser.add_argument(
        "--frames-per-scene",
        type=int,
        default=argparse.SUPPRESS,
        help="frames per scene (default 10)",
    )
    parser.add_argument(
        "--instances-per-category",
        type=int,
        default=argparse.SUPPRESS,
        help="training instances per category (default 3)",
    )
    parser.add_argument(
        "--heldout-per-category",
        type=int,
        default=argparse.SUPPRESS,
        help="held-out instances per category, used only by test scenes (default 1)",
    )
    parser.add_argument(
        "--seed", type=int, default=argparse.SUPPRESS, help="dataset seed (default 0)"
    )
    parser.add_argument(
        "--size", default=argparse.SUPPRESS, help="image size WxH (default 640x480)"
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=argparse.SUPPRESS,
        help="worker processes (default 0: render in this process)",
    )
    parser.add_argument(
        "--val-scenes",
        type=int,
        default=argparse.SUPPRESS,
        help="validation scenes: new scenes of training instances (default 1)",
    )
    parser.add_argument(
        "--val-heldout-per-category",
        type=int,
        default=argparse.SUPPRESS,
        help="instances per category seen only in the validation scenes (default 0: the "
        "validation scenes show training instances)",
    )
    parser.add_argument(
        "--test-scenes",
        type=int,
        default=argparse.SUPPRESS,
        help="test scenes of held-out instances (default 1)",
    )
    parser.add_argument(
        "--categories",
        default=argparse.SUPPRESS,
        help=f"comma-separated subset of {','.join(CATEGORIES)} (default all)",
    )
    parser.add_argument(
        "--objects-per-scene",
        default=argparse.SUPPRESS,
        help="min-max objects per scene (default 4-7)",
    )
    parser.add_argument(
        "--no-depth-noise",
        action="store_true",
        default=argparse.SUPPRESS,
        help="write exact depth (rounded to mm) without sensor noise and holes",
    )
    parser.add_argument(
        "--difficulty",
        choices=sorted(PRESETS),
        default=argparse.SUPPRESS,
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
    given = [name for name in GENERATION_OPTIONS if name in vars(args)]
    if args.recipe:
        return _run_recipe(args, given)
    for name, default in GENERATION_OPTIONS.items():
        if name not in given:
            setattr(args, name, default)
    if args.overrides:
        raise UserError(
            f"{' '.join(args.overrides)}: recipe overrides need --recipe RECIPE; without it "
            "use the options (--scenes ...)."
        )
    if not args.out:
        raise UserError("gce data synth needs --out DIR (or --recipe RECIPE).")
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
    return _report(summary)


def _run_recipe(args: argparse.Namespace, given: list[str]) -> int:
    """``--recipe``: the recipe's ``data.generate``, into its ``data.root``."""
    from gce.config.components.data import SynthCatConfig
    from gce.config.recipe import load_recipe
    from gce.data.datamodules import SynthCatDataModule

    options = (["--out"] if args.out else []) + ["--" + n.replace("_", "-") for n in given]
    if options:
        raise UserError(
            f"{', '.join(options)} with --recipe: the recipe decides the dataset. Set "
            "data.root or data.generate.<field> as overrides instead, e.g. "
            f"`gce data synth --recipe {args.recipe} data.generate.test_scenes=40`."
        )
    loaded = load_recipe(args.recipe, args.overrides)
    data = loaded.recipe.data
    config = None if data is None else data.config
    if not isinstance(config, SynthCatConfig) or config.generate is None:
        raise UserError(
            f"{args.recipe}: its data node has no `generate` section (data: "
            f"{getattr(data, 'name', None)}), so there is nothing to generate. Use a SynthCat "
            "recipe such as recipes/synthcat.yaml, or the options (--out, --scenes ...)."
        )
    summary = SynthCatDataModule.generate(config, force=args.force, progress=not args.no_progress)
    assert summary is not None
    return _report(summary)


def _report(summary: GenerationSummary) -> int:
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
