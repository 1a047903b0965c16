"""``gce export ARTIFACT_OR_CKPT --out model.pt [--recipe RECIPE]``: one self-contained model file.

The file format is described in :mod:`gce.delivery.export`.
"""

from __future__ import annotations

import argparse
import sys

from gce.delivery.export import export_model, read_export


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the verb's arguments."""
    parser.add_argument(
        "source",
        help="pose artifact directory (<runs>/artifacts/pose/<hash>/) or a checkpoint "
        "(last.ckpt, network.pt; needs --recipe)",
    )
    parser.add_argument("--out", required=True, help="model file to write (e.g. model.pt)")
    parser.add_argument(
        "--recipe",
        help="the recipe the checkpoint was trained with (the run's resolved recipe.yaml)",
    )
    parser.add_argument("--force", action="store_true", help="replace --out if it exists")


def run(args: argparse.Namespace) -> int:
    """Export, then say what the file holds."""
    from gce.commands.outputs import claim_file

    out = export_model(args.source, claim_file(args.out, args.force), recipe=args.recipe)
    content = read_export(out)
    encoder = content["image_encoder"]
    weights = (
        f"{encoder['class']} weights embedded"
        if encoder["embedded"]
        else f"{encoder['class']} weights referenced: {encoder['weights_file']} "
        f"(sha256 {encoder['weights_sha256'][:12]}…), not embedded"
    )
    extras = ", ".join(sorted(content["extra_state"])) or "none"
    size_mb = out.stat().st_size / 2**20
    sys.stderr.write(
        f"wrote {out} ({size_mb:.1f} MiB): classes {', '.join(content['categories'])}; "
        f"{weights}; extra state: {extras}\n"
    )
    return 0
