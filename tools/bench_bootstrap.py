"""Benchmark ``gce compare --ci``: the paired bootstrap on REAL275-sized result sets.

Two rows of three seeds each; every run is a synthetic REAL275-sized result set (2,750 images,
about 4.5 GT objects and 5 predictions per image, the images split over 6 test scenes as
REAL275's) with a visible fraction per GT. Times building the match tables (reading, validating
and matching every run's pickles once) and the bootstrap (1,000 scene resamples, the headline
metrics, overall and the three default visibility bins). Writes
``docs/benchmarks/bootstrap-cpu-<YYYY-MM-DD>.json``.

Run from the repository root: ``python tools/bench_bootstrap.py [--images 2750]``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from gce.experiments.bootstrap import bootstrap_difference, match_table
from gce.experiments.compare import DEFAULT_METRICS
from gce.metrics.results_io import write_results
from gce.metrics.synthetic import make_results

ROOT = Path(__file__).resolve().parents[1]


def _run(folder: Path, seed: int, images: int, scenes: int) -> None:
    results = make_results(seed, "nocs", images, max_objects=8)
    rng = np.random.default_rng(seed)
    named = []
    for k, result in enumerate(results):
        result["gt_visib_fract"] = rng.random(len(result["gt_class_ids"]))
        named.append((f"scene_{k * scenes // images}/{k:05d}", result))
    write_results(folder, named)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=2750)
    parser.add_argument("--scenes", type=int, default=6)
    parser.add_argument("--resamples", type=int, default=1000)
    parser.add_argument("--out", default=str(ROOT / "docs" / "benchmarks"))
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    metrics = list(DEFAULT_METRICS)
    with tempfile.TemporaryDirectory() as tmp:
        folders = {}
        for row in ("a", "b"):
            for seed in range(3):
                folder = Path(tmp) / f"{row}{seed}"
                # the same GT for both rows: the GT generator depends on the image stream only,
                # so the rows differ in predictions through different generator seeds per row
                _run(folder, 100 * (row == "b") + seed, args.images, args.scenes)
                folders[(row, seed)] = folder
        start, cpu_start = time.perf_counter(), time.process_time()
        tables = {
            key: match_table(folder, "nocs", "legacy", metrics) for key, folder in folders.items()
        }
        build, build_cpu = time.perf_counter() - start, time.process_time() - cpu_start
    rows_a = {s: tables[("a", s)] for s in range(3)}
    rows_b = {s: tables[("b", s)] for s in range(3)}
    start, cpu_start = time.perf_counter(), time.process_time()
    result = bootstrap_difference(rows_a, rows_b, resamples=args.resamples)
    boot, boot_cpu = time.perf_counter() - start, time.process_time() - cpu_start
    preds = sum(len(r.image) for t in tables.values() for r in t.iou)
    report = {
        "benchmark": (
            "gce compare --ci: paired scene-clustered bootstrap (tools/bench_bootstrap.py)"
        ),
        "date": datetime.date.today().isoformat(),
        "machine": {
            "cpus": os.cpu_count(),
            "python": sys.version.split()[0],
            "numpy": np.__version__,
            "platform": platform.platform(),
            "load_average_at_start": [round(v, 2) for v in os.getloadavg()],
        },
        "notes": (
            "The two rows use different synthetic result sets (the bench times the computation; "
            "it does not model a real paired comparison). The development machine has 2 cores "
            "shared by several engineers: 'seconds' are wall time under that load, "
            "'cpu_seconds' the process's CPU time (numpy single-threaded here)."
        ),
        "dataset": {
            "runs": len(tables),
            "images_per_run": args.images,
            "scenes": args.scenes,
            "predictions_per_run": preds // len(tables),
        },
        "resamples": args.resamples,
        "metrics": metrics,
        "bins": sorted({k[0] for k in result.intervals}),
        "seconds": {
            "match_tables_all_runs": round(build, 2),
            "bootstrap": round(boot, 2),
            "bootstrap_per_1000_resamples_per_run": round(
                boot / len(tables) * 1000 / args.resamples, 2
            ),
        },
        "cpu_seconds": {
            "match_tables_all_runs": round(build_cpu, 2),
            "bootstrap": round(boot_cpu, 2),
        },
    }
    out = Path(args.out) / f"bootstrap-cpu-{report['date']}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report["seconds"]), "->", out)


if __name__ == "__main__":
    main()
