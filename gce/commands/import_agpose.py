"""``gce import-agpose CKPT --dataset housecat6d|real275 --out model.pt``.

See docs/reference-behaviour.md#checkpoints.

Converts an official AG-Pose checkpoint (``log/<config>/ckpt/epoch_<N>.pt``) into gce's
AG-Pose-compatible ``none``-prior network and writes the model file ``gce export`` writes
(:mod:`gce.delivery.export`; the recipe and checks in :mod:`gce.delivery.agpose_import`), so
``gce test model.pt data.root=DIR``, ``gce predict --model model.pt`` and ``gce.load_model``
read it like any trained gce model.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import cast


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the verb's arguments."""
    from gce.delivery.agpose_import import AGPOSE_DATASETS

    parser.add_argument("checkpoint", type=Path, help="AG-Pose epoch_<N>.pt (a state dict)")
    parser.add_argument(
        "--dataset",
        required=True,
        choices=sorted(AGPOSE_DATASETS),
        help="the config it was trained with: housecat6d (10 classes) or real275 "
        "(AG-Pose's CAMERA+REAL config, 6 classes)",
    )
    parser.add_argument(
        "--out", type=Path, required=True, help="the gce model file to write (model.pt)"
    )
    parser.add_argument("--force", action="store_true", help="overwrite --out if it exists")


def run(args: argparse.Namespace) -> int:
    """Import, write ``--out``, print what was consumed; 0 on success."""
    from gce.commands.outputs import claim_file
    from gce.delivery.agpose_import import ImportReport, import_agpose, save_import

    out = claim_file(args.out, args.force)
    network, section = import_agpose(args.checkpoint, args.dataset)
    report = cast(ImportReport, network.import_report)
    save_import(network, section, args.dataset, str(args.checkpoint), out)
    dropped = f", dropped {', '.join(report.keys_dropped)}" if report.keys_dropped else ""
    counters = (
        f", {len(report.counters_missing)} missing num_batches_tracked kept at 0"
        if report.counters_missing
        else ""
    )
    sys.stdout.write(
        f"imported {args.checkpoint} ({args.dataset}): {report.keys_consumed} AG-Pose tensors "
        f"consumed{dropped}{counters}; {report.parameters:,} parameters "
        f"({report.trainable_parameters:,} trainable, frozen DINOv2 ViT-S/14 excluded)\n"
        f"wrote {out}\n"
    )
    return 0
