"""Row-chunked evaluation of per-row work, so large intermediates are never whole.

GAFA's keypoint-pair and neighbour tensors and PointNet++'s grouped features (paper §3.1;
docs/performance.md#gafa-memory-traffic) are (B, rows, k, C) intermediates that are reduced
per row. Made whole at the paper's sizes they cost more in page faults and memory traffic than
their matmuls; made a few rows at a time they stay in cache. Every row's result is unchanged.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

__all__ = ["CHUNK_FLOATS", "over_row_chunks"]

CHUNK_FLOATS = 1 << 20
"""Floats (4 MB) of one chunk's largest intermediate."""


def over_row_chunks(compute: Callable[[slice], Tensor], rows: int, floats_per_row: int) -> Tensor:
    """``compute(slice)`` over chunks of ``rows`` along dim 1, concatenated along dim 1.

    Args:
        compute: Returns the result of the rows in the slice, ``(B, len(slice), ...)``.
        rows: Rows along dim 1.
        floats_per_row: Floats of the largest intermediate one row makes; a chunk holds
            :data:`CHUNK_FLOATS` of them (at least one row).

    Returns:
        The results of all rows; ``compute(slice(None))`` itself when one chunk holds them all.
    """
    step = max(1, CHUNK_FLOATS // max(1, floats_per_row))
    if step >= rows:
        return compute(slice(None))
    return torch.cat([compute(slice(i, i + step)) for i in range(0, rows, step)], dim=1)
