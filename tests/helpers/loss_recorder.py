"""A callback writing the global (all-process mean) training loss of every step to JSON.

Under DDP each process logs the loss of its own shard of the batch; the mean over processes
is the loss of the global batch, which is what a single process at the same global batch size
logs. The file is written by rank zero (spawned workers' callback state never returns to the
launching process).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
from lightning.pytorch.callbacks import Callback


class GlobalLossRecorder(Callback):
    """Record ``mean over processes of outputs["loss"]`` per training step into ``path``.

    Args:
        path: JSON file to write (a list of floats, one per optimiser step).
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.losses: list[float] = []

    def on_train_batch_end(
        self,
        trainer: pl.Trainer,
        pl_module: pl.LightningModule,
        outputs: Any,
        batch: Any,
        batch_idx: int,
    ) -> None:
        """All-reduce this step's loss and append it."""
        loss = outputs["loss"] if isinstance(outputs, dict) else outputs
        reduced = trainer.strategy.reduce(loss.detach(), reduce_op="mean")
        self.losses.append(float(reduced))

    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        """Write the curve (rank zero)."""
        if trainer.is_global_zero:
            self.path.write_text(json.dumps(self.losses))


class ValidationRecorder(Callback):
    """Record the logged ``val/*`` metrics of every validation epoch into ``path`` (rank zero).

    Args:
        path: JSON file to write (a list of ``{metric: value}``, one per validation epoch).
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.tables: list[dict[str, float]] = []

    def on_validation_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        """Keep this epoch's table (after the module's epoch-end hook logged it)."""
        if trainer.sanity_checking:
            return
        metrics = trainer.callback_metrics
        self.tables.append({k: float(v) for k, v in metrics.items() if k.startswith("val/")})

    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        """Write the tables (rank zero)."""
        if trainer.is_global_zero:
            self.path.write_text(json.dumps(self.tables))
