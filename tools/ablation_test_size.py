"""How many test scenes the ablation needs: the bootstrap half-width of a row difference.

The ablation (docs/ablation.md#protocol-of-the-table-2-ablation) has to resolve differences of
about 3.5 points 5°2cm (paper Table 2, row 0 to row 4). This tool takes the per-image result
folders of two trained pose networks tested on one large test split (e.g. two seeds of the demo
recipe, whose difference is as large as the test draw makes it), keeps the first K test scenes
for several K, and reports the 95 % interval of their difference from the paired,
scene-clustered bootstrap of ``gce compare --ci`` (:mod:`gce.experiments.bootstrap`).
Half-width = (high − low) / 2, per metric.

    python tools/ablation_test_size.py RESULTS_A RESULTS_B --scenes 4,10,20,40 --out FILE.json
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from gce.experiments.bootstrap import bootstrap_difference, match_table

METRICS = ("IoU50", "IoU75", "5deg2cm", "10deg2cm", "10deg5cm")


def subset(results: Path, scenes: list[str], into: Path) -> Path:
    """A folder of links to the result files of the given scene folders only."""
    for scene in scenes:
        (into / scene).mkdir(parents=True)
        for file in sorted((results / scene).glob("*.pkl")):
            (into / scene / file.name).symlink_to(file.resolve())
    return into


def main() -> int:
    """Print and write the half-widths."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("results_a", type=Path, help="results/ folder of network A")
    parser.add_argument("results_b", type=Path, help="results/ folder of network B (same images)")
    parser.add_argument("--scenes", default="4,10,20,40", help="test scene counts K")
    parser.add_argument("--protocol", default="housecat6d")
    parser.add_argument("--iou", default="legacy")
    parser.add_argument("--resamples", type=int, default=1000)
    parser.add_argument("--out", type=Path, default=None, help="JSON file")
    options = parser.parse_args()
    all_scenes = sorted(
        (p.name for p in options.results_a.iterdir() if p.is_dir()),
        key=lambda name: (len(name), name),
    )
    report = {
        "tool": "tools/ablation_test_size.py",
        "a": str(options.results_a),
        "b": str(options.results_b),
        "resamples": options.resamples,
        "rows": [],
    }
    with tempfile.TemporaryDirectory() as tmp:
        for k in (int(s) for s in options.scenes.split(",")):
            if k > len(all_scenes):
                parser.error(f"--scenes {k}: only {len(all_scenes)} scene folders")
            chosen = all_scenes[:k]
            tables = [
                match_table(
                    subset(folder, chosen, Path(tmp) / f"{side}{k}"),
                    options.protocol,
                    options.iou,
                    METRICS,
                    edges=None,
                )
                for side, folder in (("a", options.results_a), ("b", options.results_b))
            ]
            result = bootstrap_difference(
                {0: tables[0]}, {0: tables[1]}, resamples=options.resamples, seed=0
            )
            row = {"scenes": k, "images": result.images}
            for metric in METRICS:
                interval = result.intervals[("all", metric)]
                row[metric] = {
                    "difference": round(interval.estimate, 2),
                    "half_width": round((interval.high - interval.low) / 2, 2),
                }
            report["rows"].append(row)
            widths = ", ".join(f"{m} ±{row[m]['half_width']:.1f}" for m in METRICS)
            print(f"{k:3d} scenes ({result.images} images): {widths}")
    if options.out:
        options.out.write_text(json.dumps(report, indent=2) + "\n")
        print(f"wrote {options.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
