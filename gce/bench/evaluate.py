"""``gce evaluate`` on 2,750 synthetic result images (REAL275's test split size).

Writes deterministic per-image result pickles (:func:`gce.metrics.synthetic.make_results`:
about 4.5 GT objects and 5 predictions per image) into a temporary folder and times the verb
itself, in-process (``gce.cli.main(["evaluate", FOLDER, "--protocol", "nocs"])``: reading and
validating the pickles, matching, AP, the printed tables), as the tools/bench_evaluate.py
library timing did for its parts.
"""

from __future__ import annotations

import contextlib
import io
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any


def measure_evaluate(images: int, protocol: str = "nocs", clock: str = "wall") -> dict[str, Any]:
    """Write ``images`` result pickles, then time ``gce evaluate`` on them.

    ``clock`` names the clock ``seconds`` reads; both are reported.

    Raises:
        RuntimeError: The verb failed (its exit code and output are in the message).
    """
    from gce.cli import main
    from gce.metrics.results_io import write_result
    from gce.metrics.synthetic import make_results

    results = make_results(2750, protocol, images, max_objects=8)
    with tempfile.TemporaryDirectory(prefix="gce-bench-eval-") as folder:
        start = time.perf_counter()
        for k, result in enumerate(results):
            name = f"results_test_scene_{k // 1000}_{k % 1000:04d}.pkl"
            write_result(Path(folder) / name, result)
        written = time.perf_counter() - start
        output = io.StringIO()
        start, cpu = time.perf_counter(), time.process_time()
        with warnings.catch_warnings(), contextlib.redirect_stdout(output):
            warnings.simplefilter("ignore")
            code = main(["evaluate", folder, "--protocol", protocol])
        wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    seconds = cpu if clock == "cpu" else wall
    if code != 0:
        raise RuntimeError(f"gce evaluate exited with {code}: {output.getvalue()[-2000:]}")
    return {
        "images": images,
        "protocol": protocol,
        "gt_instances": sum(len(r["gt_class_ids"]) for r in results),
        "predictions": sum(len(r["pred_class_ids"]) for r in results),
        "write_pickles_s": written,
        "clock": clock,
        "seconds": seconds,
        "wall_s": wall,
        "cpu_s": cpu,
        "images_per_s": images / seconds,
    }
