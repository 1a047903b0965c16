"""Lightning callbacks that make a stage run resumable exactly at epoch boundaries.

``gce fit --resume`` continues an interrupted stage with ``Trainer.fit(ckpt_path=last.ckpt)``
(Lightning restores weights, optimiser, scheduler, loop counters and callback states). The
data side is already a pure function of ``(seed, epoch, index)`` (:class:`EpochSampler`, the
sample builder, the batch augmentation); :class:`EpochSeed` makes torch's, numpy's and
Python's global generators one too, so a module that draws from them in a training step
(dropout) also repeats exactly. :class:`InterruptReport` writes the progress into an
:class:`~gce.tasks.interrupt.Interrupted` passing Lightning's ``on_exception`` hook, for the
message ``gce fit`` prints.
"""

from __future__ import annotations

import random

import lightning.pytorch as pl
import numpy as np
import torch
from lightning.pytorch.callbacks import Callback

from gce.tasks.interrupt import Interrupted

__all__ = ["EpochSeed", "InterruptReport"]


class EpochSeed(Callback):
    """Seed the global generators from ``(seed, epoch)`` at the start of every training epoch.

    Args:
        seed: The stage's seed.
    """

    def __init__(self, seed: int) -> None:
        self.seed = int(seed)

    def on_train_epoch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        """Seed torch (every device), numpy and ``random`` for this epoch."""
        state = np.random.SeedSequence([self.seed, trainer.current_epoch]).generate_state(2)
        value = int(state[0]) << 32 | int(state[1])
        torch.manual_seed(value)
        np.random.seed(int(state[0]))
        random.seed(value)


class InterruptReport(Callback):
    """Record how far ``fit`` got on a :class:`~gce.tasks.interrupt.Interrupted` passing by."""

    def on_exception(
        self, trainer: pl.Trainer, pl_module: pl.LightningModule, exception: BaseException
    ) -> None:
        """Fill ``completed_epochs`` / ``max_epochs`` of an interrupt (fit only)."""
        if isinstance(exception, Interrupted) and trainer.state.fn == "fit":
            exception.completed_epochs = int(trainer.fit_loop.epoch_progress.current.completed)
            exception.max_epochs = trainer.max_epochs
