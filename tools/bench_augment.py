"""Benchmark: training augmentation of one batch (:class:`gce.data.augment.BatchAugmenter`).

Times the paper configuration's augmentation (AG-Pose's photometric and 3D steps) of a
synthetic batch (224 × 224 crops, 1024 points) on the CPU with one torch thread, at batch 12
and 32, after a warm-up call; the median of ``--repeat`` calls. Writes JSON to
``docs/benchmarks/augment-cpu-<date>.json``. Run it against another checkout (``PYTHONPATH``)
to compare implementations; it uses only the augmenter's public API.

    python tools/bench_augment.py [--repeat 5] [--out FILE]
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import statistics
import time
from pathlib import Path

import torch

from gce.data.augment import AugmentConfig, BatchAugmenter


def _batch(size: int, generator: torch.Generator) -> dict[str, torch.Tensor]:
    return {
        "points": torch.randn(size, 1024, 3, generator=generator) * 0.1 + 0.5,
        "rgb": torch.randn(size, 3, 224, 224, generator=generator),
        "index": torch.arange(size),
        "epoch": torch.zeros(size, dtype=torch.long),
    }


def _time(augmenter: BatchAugmenter, size: int, repeat: int) -> dict[str, float]:
    generator = torch.Generator().manual_seed(size)
    batch = _batch(size, generator)
    augmenter(dict(batch))  # warm-up
    seconds = []
    for _ in range(repeat):
        start = time.perf_counter()
        augmenter(dict(batch))
        seconds.append(time.perf_counter() - start)
    median = statistics.median(seconds)
    return {
        "batch": size,
        "median_s": round(median, 4),
        "min_s": round(min(seconds), 4),
        "ms_per_sample": round(1000 * median / size, 2),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = []
    for name, config in (
        ("photometric+geometric", AugmentConfig()),
        ("geometric", AugmentConfig(photometric=False)),
    ):
        augmenter = BatchAugmenter(config, seed=0)
        for size in (12, 32):
            rows.append({"config": name, **_time(augmenter, size, args.repeat)})
    report = {
        "benchmark": "augment",
        "date": datetime.date.today().isoformat(),
        "machine": platform.processor() or platform.machine(),
        "torch_threads": 1,
        "rows": rows,
    }
    out = args.out or Path(__file__).parents[1] / "docs" / "benchmarks" / (
        f"augment-cpu-{report['date']}.json"
    )
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
