"""Benchmark: SynthCat generation speed in frames/s.

Renders a small SynthCat dataset (all ten categories, sensor noise on) at 640×480 with 0 and 2
workers and at HouseCat6D's native 1096×852 with 0 workers, and writes
``docs/benchmarks/synth-cpu-<YYYY-MM-DD>.json``. The time counted is the frame loop (ray
casting, shading, noise, labels, PNG / pickle writing), including worker start-up; building
and exporting the models is excluded.

Usage::

    python tools/bench_synth.py [--frames-per-scene 6] [--scenes 2] [--out docs/benchmarks]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import tempfile
from pathlib import Path

import numpy as np
import trimesh

from gce.data.synthcat import generate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=2)
    parser.add_argument("--frames-per-scene", type=int, default=6)
    parser.add_argument("--out", default="docs/benchmarks")
    args = parser.parse_args()

    runs = [((640, 480), 0), ((640, 480), 2), ((1096, 852), 0)]
    results = []
    load_before = os.getloadavg()[0]
    for size, workers in runs:
        with tempfile.TemporaryDirectory() as tmp:
            summary = generate(
                Path(tmp) / "synthcat",
                scenes=args.scenes,
                frames_per_scene=args.frames_per_scene,
                instances_per_category=2,
                heldout_per_category=1,
                val_scenes=0,
                test_scenes=1,
                seed=0,
                size=size,
                workers=workers,
            )
        frames = sum(summary.frames.values())
        row = {
            "size": f"{size[0]}x{size[1]}",
            "workers": workers,
            "frames": frames,
            "seconds": round(summary.seconds, 3),
            "frames_per_s": round(frames / summary.seconds, 3),
            "load_average_1min_after": round(os.getloadavg()[0], 2),
        }
        print(row)
        results.append(row)

    today = datetime.date.today().isoformat()
    report = {
        "benchmark": "synthcat generation (gce data synth)",
        "date": today,
        "machine": {
            "platform": platform.platform(),
            "python": platform.python_version(),
            "cpu_count": os.cpu_count(),
            "numpy": np.__version__,
            "trimesh": trimesh.__version__,
            "embree": bool(trimesh.ray.has_embree),
            "load_average_1min_before": round(load_before, 2),
        },
        "setup": {
            "train_scenes": args.scenes,
            "test_scenes": 1,
            "frames_per_scene": args.frames_per_scene,
            "objects_per_scene": [4, 7],
            "categories": "all 10",
            "depth_noise": True,
        },
        "results": results,
        "notes": (
            "shared 2-core development machine (other jobs running: see the load averages); "
            "the 2-worker run includes starting two spawned processes, and with 2 cores and "
            "other load it cannot beat 0 workers here"
        ),
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"synth-cpu-{today}.json"
    path.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
