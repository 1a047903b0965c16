"""Generate the small example result sets under ``examples/results/`` (deterministic).

``examples/results/nocs/`` holds 30 REAL275-style per-image result pickles
(``results_test_scene_<n>_<XXXX>.pkl``, float32, random scores) and
``examples/results/housecat6d/test_scene<n>/<XXXXXX>.pkl`` 30 HouseCat6D-style ones (GT-mask
oracle detections: every score is 1.0, so ``gce evaluate`` prints its tie warning). They feed
the README quick start until the pipeline writes real results:

    gce evaluate examples/results/nocs --protocol nocs

Run from the repository root: ``python tools/make_example_results.py``.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from gce.metrics.results_io import write_result
from gce.metrics.synthetic import make_results

ROOT = Path(__file__).resolve().parents[1] / "examples" / "results"


def main() -> None:
    for name in ("nocs", "housecat6d"):
        shutil.rmtree(ROOT / name, ignore_errors=True)
    for k, result in enumerate(make_results(seed=275, protocol="nocs", num_images=30)):
        write_result(ROOT / "nocs" / f"results_test_scene_{k // 10 + 1}_{k % 10:04d}.pkl", result)
    housecat = make_results(seed=6, protocol="housecat6d", num_images=30, tied_scores=True)
    for k, result in enumerate(housecat):
        write_result(ROOT / "housecat6d" / f"test_scene{k // 6 + 1}" / f"{k % 6:06d}.pkl", result)
    print(f"wrote 60 result pickles under {ROOT}")


if __name__ == "__main__":
    main()
