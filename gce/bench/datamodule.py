"""``PoseDataModule`` training samples/s with 0 and 2 workers.

The loader is the recipe's DataModule (its sample sizes, hole filling, model clouds, one
random instance per image) on a dataset in the HouseCat6D layout: a SynthCat generated into a
temporary folder at the recipe's frame size (HouseCat6D: 1096 x 852) unless ``--data-root``
names one. Samples/s is timed after a warm-up batch (worker start, model-cloud cache), over
several epochs when the dataset is small; the batch augmentation runs in the training process
and is timed with the training step instead.
"""

from __future__ import annotations

import cProfile
import dataclasses
import io
import pstats
import time
from pathlib import Path
from typing import Any

HOUSECAT6D_FRAME = (1096, 852)
"""HouseCat6D's RGB-D frame size (width, height)."""


def frame_size(loaded: Any) -> tuple[int, int]:
    """The frame size a generated dataset gets: the recipe's SynthCat size or HouseCat6D's."""
    generate = getattr(loaded.recipe.data.config, "generate", None)
    if generate is not None:
        return int(generate.width), int(generate.height)
    return HOUSECAT6D_FRAME


def generate_dataset(
    root: Path, size: tuple[int, int], scenes: int, frames_per_scene: int
) -> dict[str, Any]:
    """Generate a small SynthCat (all ten categories) for the loader; returns what and how long."""
    from gce.data.synthcat import generate

    start = time.perf_counter()
    summary = generate(
        root,
        scenes=scenes,
        frames_per_scene=frames_per_scene,
        instances_per_category=2,
        heldout_per_category=1,
        seed=0,
        size=size,
        val_scenes=0,
        test_scenes=1,
        objects_per_scene=(4, 6),
    )
    return {
        "root": str(root),
        "frame_size": list(size),
        "frames": dict(summary.frames),
        "generate_s": time.perf_counter() - start,
    }


def build_datamodule(loaded: Any, root: str, workers: int, batch_size: int) -> Any:
    """The recipe's pose DataModule on ``root`` (no validation split, no generation)."""
    spec = loaded.recipe.data
    config = dataclasses.replace(
        spec.config, root=str(root), num_workers=workers, batch_size=batch_size, val_split=None
    )
    if hasattr(config, "generate"):
        config = dataclasses.replace(config, generate=None)
    datamodule = loaded.registry.instantiate(spec.group, spec.name, config)
    datamodule.setup("fit")
    return datamodule


def _batches(loader: Any) -> Any:
    while True:  # epochs after epochs: small datasets hold few batches
        yield from loader


def measure_datamodule(
    loaded: Any,
    root: str,
    workers: int,
    batches: int,
    batch_size: int,
    profile: bool = False,
    clock: str = "wall",
) -> dict[str, Any]:
    """Samples/s of the training loader with ``workers`` worker processes.

    With ``clock="cpu"`` the rate of an in-process loader (0 workers) comes from this
    process's CPU time; with workers the work happens in them, so the rate stays on the wall
    clock (``clock`` in the result says which).

    Returns:
        ``workers``, ``batch``, ``samples``, ``seconds``, ``wall_s``, ``cpu_s``,
        ``samples_per_s``, ``first_batch_s`` (worker start and caches) and, with ``profile``,
        ``profile`` (top functions of a cProfile run of the same loop, in-process loaders only).
    """
    datamodule = build_datamodule(loaded, root, workers, batch_size)
    if len(datamodule.train_dataloader()) == 0:
        raise ValueError(
            f"{root} has fewer training frames than one batch of {batch_size}: generate more"
        )
    loader = datamodule.train_dataloader()
    stream = _batches(loader)
    start = time.perf_counter()
    next(stream)
    first = time.perf_counter() - start
    samples = 0
    start, cpu = time.perf_counter(), time.process_time()
    for _ in range(batches):
        samples += int(next(stream)["points"].shape[0])
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    used = "cpu" if clock == "cpu" and workers == 0 else "wall"
    seconds = cpu if used == "cpu" else wall
    out: dict[str, Any] = {
        "workers": workers,
        "batch": batch_size,
        "clock": used,
        "samples": samples,
        "seconds": seconds,
        "wall_s": wall,
        "cpu_s": cpu,
        "samples_per_s": samples / seconds,
        "first_batch_s": first,
        "training_frames": len(datamodule.datasets["train"]),
    }
    if profile and workers == 0:
        profiler = cProfile.Profile()
        profiler.enable()
        for _ in range(max(batches // 2, 1)):
            next(stream)
        profiler.disable()
        out["profile"] = top_functions(profiler)
    return out


def top_functions(profiler: cProfile.Profile, limit: int = 15) -> list[dict[str, Any]]:
    """The ``limit`` functions with the most own time of a cProfile run."""
    stats = pstats.Stats(profiler, stream=io.StringIO())
    table = stats.stats  # type: ignore[attr-defined]  # real attribute, absent from typeshed
    total = sum(entry[2] for entry in table.values()) or 1.0
    rows = []
    for (path, line, name), (_, calls, own, cumulative, _) in table.items():
        rows.append(
            {
                "function": f"{Path(path).name}:{line}({name})",
                "calls": int(calls),
                "own_s": own,
                "cumulative_s": cumulative,
                "own_share": own / total,
            }
        )
    rows.sort(key=lambda row: row["own_s"], reverse=True)
    return rows[:limit]
