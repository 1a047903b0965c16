"""Benchmark: semantic-prototype cost per training instance on CPU.

For one SynthCat cup (normalised to unit diagonal), I = 1024 reconstruction points and
k = 200 (the paper's values), times each step of :func:`gce.ssr.prototypes.instance_features`:

- ``render``: 8 cube-corner ray casts (trimesh + embreex);
- ``encode_lift``: the encoder on the 8 renders plus the bilinear lift of every hit pixel;
- ``knn``: cKDTree build + 1024 × 200 query + the chunked feature mean;

at render sides 112 and 224 for ``dinov2_vits14`` (random weights of the real shape unless
``GCE_DINOV2_WEIGHTS`` is set: the cost is the same), ``vit_demo`` (default size) and the
``synthcat_parts`` oracle. Each time is the median of ``--repeat`` runs after one warm-up.
Writes ``docs/benchmarks/prototypes-cpu-<YYYY-MM-DD>.json``.

Usage::

    python tools/bench_prototypes.py [--repeat 3] [--out docs/benchmarks]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
import trimesh

from gce.config.stage_configs import PrototypesConfig
from gce.data.synthcat.shapes import CATEGORIES, build_instance, global_part_id
from gce.models.encoders.demo import RandomViTDemo, SynthCatPartsOracle
from gce.models.encoders.dinov2 import build_dinov2
from gce.ssr.prototypes import InstanceMesh, aggregate_knn, lift_features, render_views


def median_seconds(fn: Callable[[], Any], repeat: int) -> tuple[float, Any]:
    result = fn()
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), result


def cup() -> InstanceMesh:
    shape = build_instance("cup", 0, seed=0)
    diagonal = float(np.linalg.norm(shape.extents))
    mesh = trimesh.Trimesh(shape.mesh.vertices / diagonal, shape.mesh.faces, process=False)
    parts = np.asarray(global_part_id("cup", shape.part_ids.astype(np.int32)), dtype=np.int32)
    return InstanceMesh(shape.name, CATEGORIES.index("cup"), mesh, 1.0, parts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--out", default="docs/benchmarks")
    args = parser.parse_args()
    instance = cup()
    queries, _ = trimesh.sample.sample_surface(instance.mesh, 1024, seed=0)
    encoders = {
        "dinov2_vits14": build_dinov2("vits14", allow_random_init=True).eval(),
        "vit_demo": RandomViTDemo(RandomViTDemo.Config()).eval(),
        "synthcat_parts": SynthCatPartsOracle(SynthCatPartsOracle.Config()).eval(),
    }
    rows = []
    for side in (112, 224):
        settings = PrototypesConfig(image_size=side, knn=200)
        render_s, views = median_seconds(lambda s=settings: render_views(instance, s), args.repeat)
        for name, encoder in encoders.items():
            lift_s, (points, features) = median_seconds(
                lambda e=encoder, v=views: lift_features(v, e, "key"), args.repeat
            )
            knn_s, _ = median_seconds(
                lambda p=points, f=features: aggregate_knn(p, f, queries, 200), args.repeat
            )
            row = {
                "encoder": name,
                "pretrained_weights": bool(getattr(encoder, "pretrained", False)),
                "image_size": side,
                "lifted_points": len(points),
                "foreground_fraction": float(len(points) / (8 * side * side)),
                "render_s": render_s,
                "encode_lift_s": lift_s,
                "knn_s": knn_s,
                "per_instance_s": render_s + lift_s + knn_s,
            }
            rows.append(row)
            print(json.dumps(row))
    stamp = datetime.date.today().isoformat()
    result = {
        "benchmark": "prototypes",
        "date": stamp,
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "cpu_count": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "torch": torch.__version__,
        },
        "setup": "SynthCat cup, 8 cube-corner views, I = 1024 queries, k = 200, key tokens",
        "rows": rows,
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"prototypes-cpu-{stamp}.json"
    path.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
