"""Per-point image features: AG-Pose's upsample -> project -> gather, at the chosen pixels only.

AG-Pose (``model/Net.py``; docs/reference-behaviour.md#image-features) turns the ViT's
``(B, C, h, w)`` patch
tokens into per-point features by

1. ``F.interpolate(tokens, size=(H, W), mode="bilinear", align_corners=False)`` with
   ``(H, W) = (14 h, 14 w)`` (224 x 224 for a 16 x 16 grid),
2. a 1x1 ``Conv1d`` C -> 128 with bias (``feature_mlp``) on all H * W pixels,
3. ``gather`` at the points' flat pixel indices ``choose`` (row * W + col).

That materialises a ``(B, 384, 224, 224)`` tensor (77 MB per object) and spends ~40 % of the
ViT's FLOPs on pixels no point uses. Both the bilinear upsampling and the projection are linear,
and each output pixel's bilinear weights sum to one, so
``project(upsample(x))[choose] == upsample(project(x))[choose]``: this module computes the four
bilinear taps of the chosen pixels only (PyTorch's exact source-index and weight formulas for
``align_corners=False``) and projects either before (``project_first``, cheapest when there are
more points than patches) or after (``sample_first``, AG-Pose's order of operations) sampling.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor, nn


def bilinear_taps(
    choose: Tensor, grid: tuple[int, int], image_size: tuple[int, int]
) -> tuple[Tensor, Tensor]:
    """Bilinear-upsampling taps of the pixels ``choose`` (``align_corners=False``, size-based).

    Reproduces ``torch.nn.functional.interpolate(x, size=image_size, mode="bilinear",
    align_corners=False)``: source coordinate ``(dst + 0.5) * in / out - 0.5`` clamped at 0, the
    upper neighbour clamped at the last row / column, computed in float32 like the CPU kernel.

    Args:
        choose: ``(B, N)`` int64 flat pixel indices ``row * W + col`` in the ``image_size`` image.
        grid: ``(h, w)`` of the low-resolution map.
        image_size: ``(H, W)`` of the upsampled image.

    Returns:
        ``index (B, N, 4)`` flat indices into the ``h * w`` grid, in the order (top-left,
        top-right, bottom-left, bottom-right), and ``weight (B, N, 4)`` float32 (rows sum to 1).

    Raises:
        ValueError: If an index lies outside the image.
    """
    h, w = grid
    H, W = image_size
    if choose.numel() and (int(choose.min()) < 0 or int(choose.max()) >= H * W):
        raise ValueError(
            f"pixel indices must lie in [0, {H * W}) for a {H}x{W} image; got "
            f"[{int(choose.min())}, {int(choose.max())}]"
        )
    rows, cols = choose // W, choose % W

    def axis(dst: Tensor, n_in: int, n_out: int) -> tuple[Tensor, Tensor, Tensor]:
        scale = torch.tensor(n_in, dtype=torch.float32) / torch.tensor(n_out, dtype=torch.float32)
        src = (scale * (dst.to(torch.float32) + 0.5) - 0.5).clamp_min(0.0)
        lo = src.floor().to(torch.int64).clamp_max(n_in - 1)
        frac = (src - lo.to(torch.float32)).clamp(0.0, 1.0)
        hi = torch.where(lo < n_in - 1, lo + 1, lo)
        return lo, hi, frac

    r0, r1, fr = axis(rows, h, H)
    c0, c1, fc = axis(cols, w, W)
    index = torch.stack((r0 * w + c0, r0 * w + c1, r1 * w + c0, r1 * w + c1), dim=-1)
    weight = torch.stack(((1 - fr) * (1 - fc), (1 - fr) * fc, fr * (1 - fc), fr * fc), dim=-1)
    return index, weight


def _gather(tokens: Tensor, index: Tensor) -> Tensor:
    """``tokens (B, L, C)`` at ``index (B, N)`` -> ``(B, N, C)``."""
    return torch.gather(tokens, 1, index.unsqueeze(-1).expand(-1, -1, tokens.shape[-1]))


def sample_upsampled(feature_map: Tensor, choose: Tensor, image_size: tuple[int, int]) -> Tensor:
    """The bilinearly upsampled ``feature_map`` at the pixels ``choose``, without upsampling it.

    Equal (to float rounding) to ``F.interpolate(feature_map, size=image_size, mode="bilinear",
    align_corners=False).flatten(2).gather(2, choose)``, transposed to points-first.

    Args:
        feature_map: ``(B, C, h, w)``.
        choose: ``(B, N)`` int64 flat pixel indices in the ``image_size`` image.
        image_size: ``(H, W)``.

    Returns:
        ``(B, N, C)`` features.
    """
    tokens = feature_map.flatten(2).transpose(1, 2).contiguous()
    grid = (feature_map.shape[-2], feature_map.shape[-1])
    return _sample_tokens(tokens, grid, choose, image_size)


def _sample_tokens(
    tokens: Tensor, grid: tuple[int, int], choose: Tensor, image_size: tuple[int, int]
) -> Tensor:
    """:func:`sample_upsampled` on row-major tokens ``(B, h * w, C)`` -> ``(B, N, C)``."""
    index, weight = bilinear_taps(choose, grid, image_size)
    weight = weight.to(tokens.dtype).unsqueeze(-1)
    out = _gather(tokens, index[..., 0]) * weight[..., 0, :]
    for k in (1, 2, 3):  # one tap at a time: peak memory two (B, N, C) tensors
        out = out + _gather(tokens, index[..., k]) * weight[..., k, :]
    return out


class PointImageFeatures(nn.Module):
    """AG-Pose's ``feature_mlp`` (1x1 projection with bias) on upsampled tokens, at the points.

    Args:
        in_dim: Token width C (384 for ViT-S/14).
        out_dim: Projected width (AG-Pose: 128).
        order: ``"project_first"`` projects the ``h * w`` tokens, then samples (fewest FLOPs
            and memory when N > h * w); ``"sample_first"`` samples C-wide features, then
            projects (AG-Pose's order of operations). Equal to float rounding.
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int = 128,
        order: Literal["project_first", "sample_first"] = "project_first",
    ) -> None:
        super().__init__()
        if order not in ("project_first", "sample_first"):
            raise ValueError(f"order must be 'project_first' or 'sample_first', got {order!r}")
        self.order = order
        self.proj = nn.Linear(in_dim, out_dim)

    def forward(self, feature_map: Tensor, choose: Tensor, image_size: tuple[int, int]) -> Tensor:
        """Per-point features ``(B, N, out_dim)``.

        Args:
            feature_map: ``(B, in_dim, h, w)`` encoder tokens.
            choose: ``(B, N)`` int64 flat pixel indices (row * W + col) of the points in the
                ``image_size`` crop.
            image_size: ``(H, W)`` of the crop the pixel indices refer to (AG-Pose: 14 h x 14 w).
        """
        grid = (feature_map.shape[-2], feature_map.shape[-1])
        tokens = feature_map.flatten(2).transpose(1, 2)  # (B, h*w, in_dim)
        if self.order == "sample_first":
            return self.proj(_sample_tokens(tokens.contiguous(), grid, choose, image_size))
        return _sample_tokens(self.proj(tokens), grid, choose, image_size)
