"""``gce bench``: speed, memory and FLOPs of GCE-Pose on this machine (docs/performance.md).

One run measures, for a recipe's pose network built with random weights (no downloads; inputs
synthesised at the recipe's sizes):

- the machine's practical float32 matmul rate (:mod:`gce.bench.machine`), the FLOP limit every
  ratio refers to;
- pose inference per object at batch 1 and 8, with and without the image encoder
  (:mod:`gce.bench.inference`);
- a training step (augmentation, forward, loss, backward, Adam + CyclicLR) at batch 8 and 36
  (:mod:`gce.bench.train_step`);
- stage-2 reconstruction per object (:mod:`gce.bench.stage2`);
- ``PoseDataModule`` training samples/s with 0 and 2 workers on a generated SynthCat at the
  recipe's sample sizes (:mod:`gce.bench.datamodule`);
- ``gce evaluate`` on 2,750 synthetic result images (:mod:`gce.bench.evaluate`);
- FLOPs per object with ``FlopCounterMode``, attention included (:mod:`gce.bench.flops`), and
  the trainable parameters.

Each measure runs in its own spawned process by default, so its peak RSS is its own
(:mod:`gce.bench.runner`). :mod:`gce.bench.targets` checks the performance targets and
:mod:`gce.bench.report` prints the rich table and writes the JSON.
"""

from __future__ import annotations

from gce.bench.runner import BenchOptions, run_bench

__all__ = ["BenchOptions", "run_bench"]
