"""Benchmark: PoseDataModule training samples/s with 0 and 2 workers (paper configuration).

Generates a SynthCat dataset at HouseCat6D's image size (1096×852) unless ``--root`` is
given, then times the training loader (1024 points, 224 crop, hole filling, model clouds;
batch 12 by default, samples/s does not depend on it) after a warm-up batch, and the
augmentation of one batch on the CPU. Writes JSON to
``docs/benchmarks/datamodule-cpu-<date>.json``.

    python tools/bench_datamodule.py [--root DIR] [--batches 3] [--out FILE]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import torch

from gce.data.datamodules import HouseCat6DDataModule


def _time_loader(root: Path, workers: int, batches: int, batch_size: int) -> dict:
    config = HouseCat6DDataModule.Config(
        root=str(root), batch_size=batch_size, num_workers=workers, val_split=None
    )
    dm = HouseCat6DDataModule(config)
    dm.setup("fit")
    loader = iter(dm.train_dataloader())
    next(loader)  # warm-up: worker start, model clouds cached
    start = time.perf_counter()
    samples = 0
    for _ in range(batches):
        batch = next(loader)
        samples += batch["points"].shape[0]
    seconds = time.perf_counter() - start
    dm.trainer = type("T", (), {"training": True, "validating": False, "sanity_checking": False})
    start = time.perf_counter()
    dm.on_after_batch_transfer(batch, 0)
    augment = time.perf_counter() - start
    return {
        "workers": workers,
        "samples": samples,
        "seconds": round(seconds, 3),
        "samples_per_s": round(samples / seconds, 2),
        "augment_batch_s_cpu": round(augment, 3),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=None, help="HouseCat6D-layout dataset")
    parser.add_argument("--batches", type=int, default=5)
    parser.add_argument("--batch-size", type=int, default=12)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    tmp = None
    root = args.root
    if root is None:
        from gce.data.synthcat import generate

        tmp = tempfile.TemporaryDirectory(prefix="bench_dm_")
        root = Path(tmp.name) / "synthcat"
        generate(
            root,
            scenes=2,
            frames_per_scene=40,
            instances_per_category=2,
            heldout_per_category=1,
            size=(1096, 852),
            val_scenes=0,
            test_scenes=1,
            seed=0,
        )
    results = [_time_loader(root, w, args.batches, args.batch_size) for w in (0, 2)]
    report = {
        "benchmark": "PoseDataModule training loader, samples/s",
        "date": datetime.date.today().isoformat(),
        "config": {
            "num_points": 1024,
            "image_size": 224,
            "model_points": 1024,
            "fill_depth": True,
            "batch_size": args.batch_size,
            "image": "1096x852 SynthCat" if args.root is None else str(args.root),
        },
        "machine": {
            "cpus": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "platform": platform.platform(),
            "python": platform.python_version(),
        },
        "note": "shared 2-core development machine; timings vary by about ±20 %",
        "results": results,
    }
    out = args.out or Path("docs/benchmarks") / f"datamodule-cpu-{report['date']}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
