"""One training step of the pose task: augment, forward, loss, backward, Adam + CyclicLR.

The step is :meth:`gce.tasks.pose.PoseTask.training_step`'s work without Lightning's logging:
the recipe's batch augmentation (:class:`gce.data.augment.BatchAugmenter`, which Lightning runs
in the training process after the batch transfer), :meth:`PoseTask.predict_batch`, the
recipe's loss, ``backward`` and the optimiser and scheduler of
:meth:`PoseTask.configure_optimizers`. ``step_s`` times forward + loss + backward + optimizer
(the target's definition) and ``augment_s`` the augmentation separately.
"""

from __future__ import annotations

import statistics
import time
from typing import Any

from gce.bench.flops import count_flops
from gce.bench.machine import synchronize
from gce.bench.model import BenchModel


def make_task(model: BenchModel) -> Any:
    """The :class:`~gce.tasks.pose.PoseTask` of the recipe around the benchmarked network."""
    from gce.models.losses import PoseLoss
    from gce.tasks.pose import PoseTask

    pose = model.loaded.recipe.pose
    evaluation = model.loaded.recipe.evaluation
    return PoseTask(
        model.network,
        PoseLoss(pose.loss),
        pose.optimizer,
        evaluation.protocol,
        "legacy" if evaluation.iou == "both" else evaluation.iou,
        total_steps=1000,
    ).to(model.device)


def measure_train_step(
    model: BenchModel, batch_size: int, repeat: int, limit_gflops: float, clock: str = "wall"
) -> dict[str, Any]:
    """Count the FLOPs of one forward + backward (the warm-up), then time ``repeat`` steps.

    Returns:
        ``batch``, ``step_s`` (median of forward + loss + backward + optimizer on ``clock``),
        ``min_step_s``, ``wall_step_s`` and ``cpu_step_s`` (both clocks), ``augment_s``
        (median), ``samples_per_s`` (of ``step_s``), ``gflop_per_object`` (forward +
        backward), ``achieved_gflops`` and ``ratio_to_limit``. No per-module FLOPs: the
        module tracker of ``FlopCounterMode`` attributes backward FLOPs to several modules at
        once (the inference measures report the forward's).
    """
    task = make_task(model)
    task.train()
    optimizers = task.configure_optimizers()
    optimizer, scheduler = optimizers["optimizer"], optimizers["lr_scheduler"]["scheduler"]

    def augmented(step: int) -> dict[str, Any]:
        return model.batch(batch_size, train=True, seed=1000 + step)

    def step(batch: dict[str, Any]) -> None:
        _, prediction = task.predict_batch(batch)
        total = task.loss(prediction, task.target(batch))["total"]
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        optimizer.step()
        scheduler.step()
        synchronize(model.device)

    def loss_and_backward() -> None:
        _, prediction = task.predict_batch(batch)
        task.loss(prediction, task.target(batch))["total"].backward()

    batch = augmented(-1)
    # the counted forward + backward is also the warm-up (allocator, lazy initialisation)
    flops = count_flops(loss_and_backward, task.network, inference=False)
    walls, cpus, augments = [], [], []
    for k in range(max(repeat, 1)):
        start, cpu = time.perf_counter(), time.process_time()
        batch = augmented(k + 1)
        synchronize(model.device)
        middle, cpu_middle = time.perf_counter(), time.process_time()
        step(batch)
        walls.append(time.perf_counter() - middle)
        cpus.append(time.process_time() - cpu_middle)
        augments.append((middle - start) if clock == "wall" else (cpu_middle - cpu))
    chosen = cpus if clock == "cpu" else walls
    median, augment = statistics.median(chosen), statistics.median(augments)
    achieved = flops["total"] / median / 1e9
    return {
        "batch": batch_size,
        "runs": len(walls),
        "clock": clock,
        "step_s": median,
        "min_step_s": min(chosen),
        "wall_step_s": statistics.median(walls),
        "cpu_step_s": statistics.median(cpus),
        "augment_s": augment,
        "samples_per_s": batch_size / median,
        "samples_per_s_with_augment": batch_size / (median + augment),
        "gflop_per_object": flops["total"] / batch_size / 1e9,
        "achieved_gflops": achieved,
        "ratio_to_limit": achieved / limit_gflops,
        "trainable_parameters": sum(p.numel() for p in task.parameters() if p.requires_grad),
    }


def train_step_callable(model: BenchModel, batch_size: int) -> Any:
    """A zero-argument training step (for the profiler): returns ``(task, step)``."""
    task = make_task(model)
    task.train()
    optimizers = task.configure_optimizers()
    optimizer = optimizers["optimizer"]
    batch = model.batch(batch_size, train=True, seed=7)

    def step() -> None:
        _, prediction = task.predict_batch(batch)
        total = task.loss(prediction, task.target(batch))["total"]
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        optimizer.step()

    return task, step
