"""Benchmark ``gce evaluate``'s library path on a synthetic REAL275-sized result set.

Writes 2,750 per-image result pickles (about 4.5 GT objects and 5 predictions per image, as
REAL275's test split) into a temporary folder, then times
:func:`gce.metrics.evaluate.evaluate_path` with the dense curves (what ``gce evaluate --out``
computes before plotting), and its parts. For scale, it also times the plain-loop reference
implementation of the tests on the first images and extrapolates. Writes
``docs/benchmarks/evaluate-cpu-<YYYY-MM-DD>.json``.

Run from the repository root: ``python tools/bench_evaluate.py [--images 2750]``.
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

from gce.metrics import matching
from gce.metrics.evaluate import evaluate_path, evaluate_results
from gce.metrics.protocols import get_protocol
from gce.metrics.results_io import load_results, write_result
from gce.metrics.synthetic import make_results

ROOT = Path(__file__).resolve().parents[1]


def _timed(fn):
    start = time.perf_counter()
    value = fn()
    return value, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=2750)
    parser.add_argument("--reference-images", type=int, default=100)
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    protocol = get_protocol("nocs")
    results = make_results(2750, protocol, args.images, max_objects=8)
    gts = sum(len(r["gt_class_ids"]) for r in results)
    preds = sum(len(r["pred_class_ids"]) for r in results)
    report: dict = {
        "benchmark": "gce evaluate library path (evaluate_path, protocol nocs, legacy IoU)",
        "date": datetime.date.today().isoformat(),
        "machine": {
            "cpus": os.cpu_count(),
            "python": sys.version.split()[0],
            "numpy": np.__version__,
            "platform": platform.platform(),
            "load_average_at_start": [round(v, 2) for v in os.getloadavg()],
        },
        "notes": (
            "evaluate_path includes reading and validating the pickles and, because about 20% "
            "of the synthetic images have tied scores, the two extra tie-order evaluations of "
            "the headline grid; matching_and_ap_headline_grid is one pass without them. The "
            "development machine has 2 cores shared by several engineers."
        ),
        "dataset": {"images": args.images, "gt_instances": gts, "predictions": preds},
    }
    with tempfile.TemporaryDirectory() as folder:
        for k, result in enumerate(results):
            name = f"results_test_scene_{k // 1000}_{k % 1000:04d}.pkl"
            write_result(Path(folder) / name, result)
        _, total = _timed(lambda: evaluate_path(folder, protocol, curves=True))
        _, total_no_curves = _timed(lambda: evaluate_path(folder, protocol))
        loaded, load_time = _timed(lambda: load_results(folder, 6))
    blocks, geometry_time = _timed(lambda: matching.build_blocks(loaded, protocol, ["legacy"]))
    _, match_time = _timed(
        lambda: evaluate_results(loaded, protocol, "legacy", blocks=blocks, check_ties=False)
    )
    report["seconds"] = {
        "evaluate_path_with_curves": round(total, 3),
        "evaluate_path_without_curves": round(total_no_curves, 3),
        "load_and_validate_pickles": round(load_time, 3),
        "pair_geometry": round(geometry_time, 3),
        "matching_and_ap_headline_grid": round(match_time, 3),
    }
    sys.path.insert(0, str(ROOT / "tests" / "metrics"))
    from metrics_reference import reference_map

    subset = results[: args.reference_images]
    _, ref_time = _timed(
        lambda: reference_map(
            subset,
            protocol.synset_names,
            protocol.symmetric,
            protocol.handle_class,
            protocol.degrees,
            protocol.shifts_cm,
            protocol.iou_thresholds,
        )
    )
    report["plain_loop_reference"] = {
        "images": len(subset),
        "seconds": round(ref_time, 3),
        "extrapolated_seconds_for_all_images_headline_grid_only": round(
            ref_time * args.images / len(subset), 1
        ),
    }
    out = ROOT / "docs" / "benchmarks" / f"evaluate-cpu-{report['date']}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    print(json.dumps(report, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
