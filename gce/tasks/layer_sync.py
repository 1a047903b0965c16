"""Synchronised BatchNorm for CPU (gloo) processes, as a Lightning ``LayerSync`` plugin.

``torch.nn.SyncBatchNorm`` (what ``Trainer(sync_batchnorm=True)`` installs) runs on GPUs only:
on CPU tensors its forward raises, and ``DistributedDataParallel`` refuses CPU modules holding
it. The ``ddp_sim`` trainer preset (two CPU processes, gloo) still needs BatchNorm statistics
over the global batch, so that two processes at batch B/2 compute what one process computes at
batch B. :class:`GlooSyncBatchNorm` does that with two differentiable all-reduces per layer
(sum and count, then the centred sum of squares: the same two-pass variance as a single
process) and :class:`CPUSyncBatchNorm` swaps it in for every BatchNorm layer. GPU runs keep
Lightning's own ``TorchSyncBatchNorm``; :func:`layer_sync_for` picks.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.distributed as dist
from lightning.pytorch.plugins.layer_sync import LayerSync
from torch import Tensor, nn
from torch.nn.modules.batchnorm import _BatchNorm

__all__ = ["CPUSyncBatchNorm", "GlooSyncBatchNorm", "layer_sync_for"]


class _AllReduceSum(torch.autograd.Function):
    """Sum over all processes; every process uses the sum, so the backward sums gradients."""

    @staticmethod
    def forward(ctx: Any, tensor: Tensor) -> Tensor:
        total = tensor.clone()
        dist.all_reduce(total, op=dist.ReduceOp.SUM)
        return total

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> Tensor:
        total = grad.clone()
        dist.all_reduce(total, op=dist.ReduceOp.SUM)
        return total


def _all_reduce_sum(tensor: Tensor) -> Tensor:
    """A differentiable sum over all processes."""
    return _AllReduceSum.apply(tensor)


class GlooSyncBatchNorm(_BatchNorm):
    """BatchNorm whose training statistics cover the batches of every process (any device).

    Outside training, or without an initialised process group of more than one process, it
    is an ordinary BatchNorm. Every process must call every layer the same number of times
    (as with ``torch.nn.SyncBatchNorm``).

    Args:
        num_features: Channels (dimension 1 of the input).
        eps: Added to the variance.
        momentum: Running-statistics momentum (``None``: cumulative average).
        affine: Learn a scale and shift.
        track_running_stats: Keep running statistics.
        original: The BatchNorm class this layer replaces (restored by ``revert``).
    """

    def __init__(
        self,
        num_features: int,
        eps: float = 1e-5,
        momentum: float | None = 0.1,
        affine: bool = True,
        track_running_stats: bool = True,
        original: type[_BatchNorm] = nn.BatchNorm1d,
    ) -> None:
        super().__init__(num_features, eps, momentum, affine, track_running_stats)
        self.original = original

    def _check_input_dim(self, input: Tensor) -> None:
        if input.dim() < 2:
            raise ValueError(f"expected at least a 2D input (got {input.dim()}D input)")

    def forward(self, input: Tensor) -> Tensor:
        """Normalise with global batch statistics in training, running statistics otherwise."""
        self._check_input_dim(input)
        synced = (
            self.training
            and dist.is_available()
            and dist.is_initialized()
            and dist.get_world_size() > 1
        )
        if not synced:
            return super().forward(input)
        dims = [0, *range(2, input.dim())]
        count = input.new_tensor([input.numel() / input.shape[1]])
        totals = _all_reduce_sum(torch.cat([input.sum(dims), count]))
        total = totals[-1]
        mean = totals[:-1] / total
        shape = [1, -1] + [1] * (input.dim() - 2)
        centred = input - mean.reshape(shape)
        var = _all_reduce_sum((centred * centred).sum(dims)) / total
        if (
            self.track_running_stats
            and self.running_mean is not None
            and self.running_var is not None
            and self.num_batches_tracked is not None
        ):
            with torch.no_grad():
                self.num_batches_tracked += 1
                if self.momentum is None:
                    factor = 1.0 / float(self.num_batches_tracked)
                else:
                    factor = self.momentum
                unbiased = var * total / torch.clamp(total - 1, min=1)
                self.running_mean.mul_(1 - factor).add_(mean.detach(), alpha=factor)
                self.running_var.mul_(1 - factor).add_(unbiased.detach(), alpha=factor)
        out = centred * torch.rsqrt(var + self.eps).reshape(shape)
        if self.affine:
            out = out * self.weight.reshape(shape) + self.bias.reshape(shape)
        return out


def _swap(module: nn.Module, make: type[nn.Module] | None) -> nn.Module:
    """Replace every BatchNorm (``make`` given) or every GlooSyncBatchNorm (``make`` None)."""
    converted = module
    if make is not None and isinstance(module, _BatchNorm):
        if not isinstance(module, GlooSyncBatchNorm):
            converted = GlooSyncBatchNorm(
                module.num_features,
                module.eps,
                module.momentum,
                module.affine,
                module.track_running_stats,
                original=type(module),
            )
    elif make is None and isinstance(module, GlooSyncBatchNorm):
        converted = module.original(
            module.num_features,
            module.eps,
            module.momentum,
            module.affine,
            module.track_running_stats,
        )
    if converted is not module:
        if module.affine:
            with torch.no_grad():
                converted.weight = module.weight
                converted.bias = module.bias
        converted.running_mean = module.running_mean
        converted.running_var = module.running_var
        converted.num_batches_tracked = module.num_batches_tracked
        converted.train(module.training)
    for name, child in module.named_children():
        converted.add_module(name, _swap(child, make))
    return converted


class CPUSyncBatchNorm(LayerSync):
    """Lightning ``LayerSync`` plugin installing :class:`GlooSyncBatchNorm` for the fit."""

    def apply(self, model: nn.Module) -> nn.Module:
        """Swap every BatchNorm layer for a synchronised one (parameters and buffers shared)."""
        return _swap(model, GlooSyncBatchNorm)

    def revert(self, model: nn.Module) -> nn.Module:
        """Swap the synchronised layers back to their original BatchNorm classes."""
        return _swap(model, None)


def layer_sync_for(accelerator: str) -> LayerSync | None:
    """The BatchNorm sync plugin for an accelerator: ours on CPU, Lightning's default elsewhere.

    Returns:
        :class:`CPUSyncBatchNorm` for ``cpu``; ``None`` (use ``Trainer(sync_batchnorm=True)``)
        otherwise.
    """
    return CPUSyncBatchNorm() if accelerator == "cpu" else None
