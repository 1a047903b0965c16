"""Benchmark: stage 1 of Semantic Shape Reconstruction on CPU at the paper's sizes.

Measures, on one machine:

- the squared two-way chamfer distance (forward, forward + backward) at B = 32 on
  1024 × 1024 points, and its memory-bounding chunk size;
- the k-means++ prototype initialisation (I = 1024 centres over the pooled clouds of one
  category, seeding + Lloyd iterations);
- a short stage-1 fit (I = 1024, D = 5, Adam at ``--lr``: demo 1e-2, paper 1e-3; the
  curriculum with small caps) on SynthCat procedural instances (complete clouds: 10k
  area-weighted samples, FPS to 1024, divided by the box diagonal), reporting seconds per
  epoch and the per-category chamfer (×10⁻³, NOCS space) at the end of every phase.

Writes ``docs/benchmarks/shape-stage1-cpu-<YYYY-MM-DD>.json``.

Usage::

    python tools/bench_shape_stage1.py [--categories 3] [--instances 8] [--epochs 42]
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from gce.data.models import model_cloud
from gce.data.synthcat.shapes import CATEGORIES, build_instance
from gce.geometry.chamfer import chamfer_distance
from gce.models.shape_init import init_prototype
from gce.ssr.stage1_report import reconstruction_report
from gce.tasks.shape_stage1 import Config, ShapeStage1Task


def timed(fn: Callable[[], Any], repeat: int = 3, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


class Clouds(Dataset):
    """Fixed complete clouds in the stage-1 batch contract."""

    def __init__(self, clouds: list[torch.Tensor], categories: list[int]) -> None:
        self.clouds, self.categories = clouds, categories

    def __len__(self) -> int:
        return len(self.clouds)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        return {
            "points": self.clouds[index],
            "category": torch.tensor(self.categories[index]),
            "instance_id": torch.tensor(index),
        }


class EpochTimer(pl.Callback):
    """Wall time of every training epoch."""

    def __init__(self) -> None:
        self.times: list[float] = []

    def on_train_epoch_start(self, trainer: pl.Trainer, module: pl.LightningModule) -> None:
        """Start the clock."""
        self.start = time.perf_counter()

    def on_train_epoch_end(self, trainer: pl.Trainer, module: pl.LightningModule) -> None:
        """Stop the clock."""
        self.times.append(time.perf_counter() - self.start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--categories", type=int, default=3)
    parser.add_argument("--instances", type=int, default=8)
    parser.add_argument("--epochs", type=int, default=42)
    parser.add_argument("--lr", type=float, default=1e-2, help="demo value (paper: 1e-3)")
    parser.add_argument("--out", type=Path, default=Path("docs/benchmarks"))
    args = parser.parse_args()
    torch.manual_seed(0)
    result: dict[str, Any] = {
        "machine": platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
    }

    g = torch.Generator().manual_seed(0)
    x = torch.randn(32, 1024, 3, generator=g, requires_grad=True)
    y = torch.randn(32, 1024, 3, generator=g)
    result["chamfer_b32_1024x1024_forward_ms"] = timed(lambda: chamfer_distance(x.detach(), y))
    result["chamfer_b32_1024x1024_forward_backward_ms"] = timed(
        lambda: chamfer_distance(x, y).backward()
    )

    names = list(CATEGORIES[: args.categories])
    start = time.perf_counter()
    clouds, instances = [], []
    for k, name in enumerate(names):
        for j in range(args.instances):
            shape = build_instance(name, j, seed=0)
            cloud = model_cloud(shape.mesh, 1024, 10000, seed=j)
            cloud = cloud / float(np.linalg.norm(shape.extents))
            clouds.append(torch.from_numpy(np.ascontiguousarray(cloud, dtype=np.float32)))
            instances.append((shape.name, k))
    result["cloud_sampling_s_per_instance"] = (time.perf_counter() - start) / len(clouds)

    first = clouds[: args.instances]
    result["kmeans_pp_init_ms"] = timed(
        lambda: init_prototype(first, 1024, "kmeans++", seed=0, kmeans_iterations=5),
        repeat=1,
        warmup=0,
    )
    result["kmeans_pp_pooled_points"] = 1024 * len(first)

    config = Config(plateau_patience=3, phase_max_epochs=6, epochs=args.epochs, lr=args.lr)
    task = ShapeStage1Task(config, instances, names)
    loader = DataLoader(
        Clouds(clouds, [c for _, c in instances]), batch_size=len(clouds), shuffle=True
    )
    timer = EpochTimer()
    trainer = pl.Trainer(
        max_epochs=args.epochs,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[timer],
    )
    start = time.perf_counter()
    trainer.fit(task, loader)
    result["fit_s"] = time.perf_counter() - start
    result["epoch_s_median"] = statistics.median(timer.times)
    result["fit_setup"] = {
        "categories": names,
        "instances_per_category": args.instances,
        "batch_size": len(clouds),
        "epochs": args.epochs,
        "config": {"plateau_patience": 3, "phase_max_epochs": 6, "lr": config.lr},
    }
    report = reconstruction_report(task.to_artifact())
    result["final_chamfer_e-3"] = report.chamfer
    result["final_average_e-3"] = report.average
    result["phase_end_loss_e-3"] = {
        name: [(r["phase"], r["reason"], round(1e3 * r["end_loss"], 3)) for r in records]
        for name, records in task.schedule().items()
    }
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"shape-stage1-cpu-{datetime.date.today().isoformat()}.json"
    path.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
