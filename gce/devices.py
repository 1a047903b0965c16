"""Torch device names given by the user (``gce predict --device``, ``prototypes.device``).

A name is checked twice: :func:`device_name_problem` says whether it can name a device at all
(torch-free, so recipe validation can use it), :func:`resolve_device` whether this machine and
this torch build have it. Either failure is a :class:`~gce.errors.UserError` naming the option
and the devices there are, never torch's ``RuntimeError`` from the first tensor moved there.
"""

from __future__ import annotations

import re
from typing import Any

from gce.errors import UserError

__all__ = ["device_name_problem", "resolve_device"]

_DEVICE = re.compile(r"^(cpu|cuda|mps|xpu)(:\d+)?$")
_EXAMPLES = "cpu, cuda, cuda:1 or mps"


def device_name_problem(name: str) -> str | None:
    """Return why ``name`` is not a torch device name, or None (no torch import)."""
    if _DEVICE.match(name.strip()):
        return None
    return f"{name!r} is not a torch device name; use {_EXAMPLES}."


def resolve_device(name: str, flag: str = "--device") -> Any:
    """Return ``torch.device(name)`` after checking this machine has that device.

    Raises:
        UserError: The name is malformed, or torch here has no such device.
    """
    import torch

    problem = device_name_problem(name)
    if problem:
        raise UserError(f"{flag}: {problem}")
    device = torch.device(name.strip())
    if device.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            build = f"CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
            raise UserError(
                f"{flag} {name}: this torch ({torch.__version__}, {build}) sees no CUDA GPU. Run "
                f"on a machine with a GPU and a CUDA build of torch, or use {flag} cpu."
            )
        if device.index is not None and device.index >= count:
            raise UserError(
                f"{flag} {name}: this machine has {count} CUDA device(s), cuda:0..cuda:"
                f"{count - 1}; choose one of them."
            )
    if device.type == "mps" and not torch.backends.mps.is_available():
        raise UserError(f"{flag} {name}: MPS (Apple GPU) is not available here; use {flag} cpu.")
    if device.type == "xpu" and not (hasattr(torch, "xpu") and torch.xpu.is_available()):
        raise UserError(f"{flag} {name}: no Intel XPU is available here; use {flag} cpu.")
    return device
