"""FLOP counting with ``torch.utils.flop_counter.FlopCounterMode``, attention included.

``FlopCounterMode`` counts 2 x MAC of matmuls (``mm``, ``addmm``, ``bmm``, ``baddbmm``),
convolutions and the CUDA attention kernels, but not the CPU fused attention
``aten._scaled_dot_product_flash_attention_for_cpu`` (and its backward) that
``F.scaled_dot_product_attention`` dispatches to on the CPU: without :data:`CPU_ATTENTION`
every attention block of the keypoint detector, the NOCS head, the fusion and the ViT would
count only its projections. Elementwise work (softmax, norms, activations) is not counted,
as usual.

``FlopCounterMode``'s module tracker needs autograd-visible parameters: counting under
``no_grad`` raises on parameter views (``kpt_query.expand``), so :func:`count_flops` freezes the
parameters while it counts an inference call (FLOPs do not depend on it).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

import torch
from torch import nn
from torch.utils.flop_counter import (
    FlopCounterMode,
    sdpa_backward_flop_count,
    sdpa_flop_count,
)

_aten = torch.ops.aten


def _cpu_attention(query, key, value, *args: Any, out_shape: Any = None, **kwargs: Any) -> int:
    return sdpa_flop_count(query, key, value)


def _cpu_attention_backward(
    grad_out, query, key, value, *args: Any, out_shape: Any = None, **kwargs: Any
) -> int:
    return sdpa_backward_flop_count(grad_out, query, key, value)


CPU_ATTENTION: dict[Any, Callable[..., int]] = {}
"""FLOP formulas of the CPU fused attention kernels (the CUDA ones are built in)."""
if hasattr(_aten, "_scaled_dot_product_flash_attention_for_cpu"):
    CPU_ATTENTION[_aten._scaled_dot_product_flash_attention_for_cpu] = _cpu_attention
if hasattr(_aten, "_scaled_dot_product_flash_attention_for_cpu_backward"):
    CPU_ATTENTION[_aten._scaled_dot_product_flash_attention_for_cpu_backward] = (
        _cpu_attention_backward
    )


@contextlib.contextmanager
def frozen_parameters(module: nn.Module) -> Iterator[None]:
    """Temporarily set ``requires_grad=False`` on every parameter of ``module``."""
    flags = [(p, p.requires_grad) for p in module.parameters()]
    try:
        for p, _ in flags:
            p.requires_grad_(False)
        yield
    finally:
        for p, flag in flags:
            p.requires_grad_(flag)


def count_flops(
    fn: Callable[[], Any], module: nn.Module | None = None, inference: bool = True
) -> dict[str, Any]:
    """Count the FLOPs of one call of ``fn``.

    Args:
        fn: The work (e.g. a forward pass, or forward + backward).
        module: The network ``fn`` runs: its parameters are frozen for an inference count, and
            its top-level children are reported separately.
        inference: Count under ``no_grad`` (``False``: with autograd, for backward passes).

    Returns:
        ``total`` FLOPs, ``by_module`` (FLOPs of each top-level child of ``module`` that did
        any, plus modules outside it such as a bound shape bank's regressor), and ``by_op``.
    """
    frozen = frozen_parameters(module) if inference and module is not None else None
    with contextlib.ExitStack() as stack:
        if frozen is not None:
            stack.enter_context(frozen)
        if inference:
            stack.enter_context(torch.no_grad())
        counter = stack.enter_context(
            FlopCounterMode(
                display=False,
                depth=None,  # type: ignore[arg-type]  # None: every module level
                custom_mapping=CPU_ATTENTION,
            )
        )
        fn()
    counts = counter.get_flop_counts()
    by_op: dict[str, int] = {}
    for op, value in counts.get("Global", {}).items():
        name = str(getattr(op, "__name__", op)).split(".")[0]
        by_op[name] = by_op.get(name, 0) + int(value)
    by_module: dict[str, int] = {}
    root = type(module).__name__ if module is not None else None
    for name, ops in counts.items():
        parts = name.split(".")
        if name == "Global" or root is None:
            continue
        if parts[0] == root and len(parts) == 2:
            by_module[parts[1]] = int(sum(ops.values()))
    return {"total": int(counter.get_total_flops()), "by_module": by_module, "by_op": by_op}
