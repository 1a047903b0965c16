"""Activation checkpointing that neither repeats point sampling nor double-counts BatchNorm.

``torch.utils.checkpoint`` (non-reentrant) frees a block's activations after its forward pass
and recomputes them during backward, trading time for memory (Chen et al. 2016, "Training Deep
Nets with Sublinear Memory Cost"). Two things would change the training if left alone:

- a recomputed BatchNorm in training mode updates its running statistics a second time; the
  recomputation here runs inside a context that restores every running statistic of the block
  afterwards, so they equal those of a run without checkpointing;
- point sampling (FPS, ball query, kNN) inside the block would run again; callers compute the
  indices outside the checkpointed function and pass them in.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

__all__ = ["frozen_batchnorm_statistics", "maybe_checkpoint"]


@contextlib.contextmanager
def frozen_batchnorm_statistics(module: nn.Module) -> Iterator[None]:
    """Run the body, then put every BatchNorm buffer of ``module`` back as it was."""
    saved = [
        (buffer, buffer.clone())
        for norm in module.modules()
        if isinstance(norm, nn.modules.batchnorm._BatchNorm)
        for buffer in (norm.running_mean, norm.running_var, norm.num_batches_tracked)
        if buffer is not None
    ]
    try:
        yield
    finally:
        with torch.no_grad():
            for buffer, value in saved:
                buffer.copy_(value)


def _needs_graph(args: tuple[Any, ...], module: nn.Module) -> bool:
    if not torch.is_grad_enabled():
        return False
    if any(isinstance(a, Tensor) and a.requires_grad for a in args):
        return True
    return any(p.requires_grad for p in module.parameters())


def maybe_checkpoint(
    enabled: bool, module: nn.Module, function: Callable[..., Any], *args: Any
) -> Any:
    """``function(*args)``, checkpointed when ``enabled`` and an autograd graph is being built.

    Args:
        enabled: The recipe switch (``pose.network.activation_checkpointing``).
        module: The module whose parameters and BatchNorm buffers ``function`` uses.
        function: The block to recompute in backward; it must not sample points.
        *args: Its inputs (tensors, or plain values).

    Returns:
        What ``function`` returns.
    """
    if not enabled or not _needs_graph(args, module):
        return function(*args)
    return checkpoint(
        function,
        *args,
        use_reentrant=False,
        context_fn=lambda: (contextlib.nullcontext(), frozen_batchnorm_statistics(module)),
    )
