"""Stop training at the first non-finite loss, naming the step and the loss term.

A NaN or infinite loss never recovers: every later step multiplies it into the weights. All
training tasks (the pose network, paper §3.4; the shape stages, §3.2) check their named loss
terms every step and raise :class:`~gce.errors.NonFiniteLossError`, which ``gce fit`` prints
as one paragraph (exit code 2, no traceback unless ``--debug``). The weights of the last
finished epoch stay in the run's ``last.ckpt``.
"""

from __future__ import annotations

from collections.abc import Mapping

import lightning.pytorch as pl
import torch
from torch import Tensor

from gce.errors import NonFiniteLossError
from gce.models.losses import nonfinite_terms

__all__ = ["check_training_loss"]


def check_training_loss(
    task: pl.LightningModule, terms: Mapping[str, Tensor], batch_idx: int
) -> None:
    """Raise when any loss term of this training step is NaN or infinite.

    Args:
        task: The training task (for its name, global step and epoch).
        terms: Loss terms by name (the total may be one of them).
        batch_idx: The step's batch index within the epoch.

    Raises:
        NonFiniteLossError: Naming the task, global step, epoch, batch and every bad term.
    """
    bad = nonfinite_terms(terms)
    if not bad:
        return
    values = ", ".join(f"{name}={_show(terms[name])}" for name in bad)
    raise NonFiniteLossError(
        f"{type(task).__name__}: training stopped at global step {task.global_step} (epoch "
        f"{task.current_epoch}, batch {batch_idx}): non-finite loss term(s) {values}. Lower the "
        "learning rate in the recipe's optimizer section, or check the data with `gce data "
        "check`; the last finished epoch, if any, is in the run's checkpoints/last.ckpt."
    )


def _show(value: Tensor) -> str:
    flat = value.detach().float().reshape(-1)
    if flat.numel() == 1:
        return str(flat.item())
    finite = torch.isfinite(flat)
    return f"{int((~finite).sum())} of {flat.numel()} values non-finite"
