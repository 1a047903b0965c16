"""FLOPs of the per-point image features in AG-Pose's order against gce's exact reformulation.

AG-Pose (``model/Net.py``; docs/reference-behaviour.md#image-features) upsamples the ViT tokens to
the full crop,
projects every pixel with a 1x1 convolution (384 -> 128) and gathers the points' pixels: at 224
that projection alone is 224² x 384 x 128 x 2 = 4.93 GFLOPs per object, an avoidable
full-resolution projection. :class:`gce.models.image_features.PointImageFeatures` computes the
same features (equal to float rounding; tests/models/test_image_features.py) from the chosen
pixels' bilinear taps only, projecting the h x w tokens first (``project_first``, the default)
or the sampled features (``sample_first``). :func:`projection_flops` counts all three on the
benchmarked network's own projection and inputs.
"""

from __future__ import annotations

import functools
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from gce.bench.flops import count_flops
from gce.models.image_features import PointImageFeatures


def agpose_point_features(
    tokens: Tensor, choose: Tensor, image_size: tuple[int, int], weight: Tensor, bias: Tensor
) -> Tensor:
    """AG-Pose's literal order: interpolate to the full crop, Conv1d 1x1 on every pixel, gather.

    Args:
        tokens: ``(B, C, h, w)`` encoder tokens.
        choose: ``(B, N)`` flat pixel indices in the ``image_size`` crop.
        image_size: ``(H, W)``.
        weight: ``(out, C)`` projection weight.
        bias: ``(out,)`` projection bias.

    Returns:
        ``(B, N, out)`` per-point features.
    """
    b, c = tokens.shape[:2]
    full = F.interpolate(tokens, size=image_size, mode="bilinear", align_corners=False)
    projected = F.conv1d(full.reshape(b, c, -1), weight.unsqueeze(-1), bias)
    index = choose.unsqueeze(1).expand(-1, projected.shape[1], -1)
    return torch.gather(projected, 2, index).transpose(1, 2)


def projection_flops(network: Any, batch: dict[str, Any]) -> dict[str, Any]:
    """GFLOPs per object of the three formulations on ``batch`` (its encoder tokens).

    Returns:
        ``agpose_full_resolution``, ``sample_first`` and ``project_first`` GFLOPs per object,
        ``default`` (the network's order), ``saved_by_default`` against AG-Pose and
        ``max_abs_difference`` of the default's output from AG-Pose's.
    """
    image = batch[network.image_encoder.input_key]
    size = (image.shape[-2], image.shape[-1])
    choose = batch["choose"]
    with torch.no_grad():
        tokens = network.image_tokens(image)
    proj = network.feature_mlp.proj
    objects = image.shape[0]
    out: dict[str, Any] = {}
    with torch.no_grad():
        reference = agpose_point_features(tokens, choose, size, proj.weight, proj.bias)
    out["agpose_full_resolution"] = (
        count_flops(lambda: agpose_point_features(tokens, choose, size, proj.weight, proj.bias))[
            "total"
        ]
        / objects
        / 1e9
    )
    for order in ("sample_first", "project_first"):
        module = PointImageFeatures(proj.in_features, proj.out_features, order=order)
        module.proj = proj
        out[order] = count_flops(functools.partial(module, tokens, choose, size), module)["total"]
        out[order] = out[order] / objects / 1e9
    default = network.feature_mlp.order
    with torch.no_grad():
        ours = network.feature_mlp(tokens, choose, size)
    out["default"] = default
    out["saved_by_default"] = out["agpose_full_resolution"] - out[default]
    out["max_abs_difference"] = float((ours - reference).abs().max())
    return out
