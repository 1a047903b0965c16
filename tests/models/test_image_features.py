"""Per-point image features equal AG-Pose's full-resolution upsample -> project -> gather."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from gce.models.image_features import PointImageFeatures, bilinear_taps, sample_upsampled


def agpose_reference(tokens, choose, image_size, weight, bias):
    """model/Net.py: interpolate to the full image, Conv1d 1x1 on every pixel, gather."""
    B, C = tokens.shape[:2]
    full = F.interpolate(tokens, size=image_size, mode="bilinear", align_corners=False)
    projected = F.conv1d(full.reshape(B, C, -1), weight.unsqueeze(-1), bias)  # (B, out, H*W)
    index = choose.unsqueeze(1).expand(-1, projected.shape[1], -1)
    return torch.gather(projected, 2, index).transpose(1, 2)  # (B, N, out)


def random_choose(B: int, N: int, H: int, W: int, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    choose = torch.randint(0, H * W, (B, N), generator=gen)
    corners = torch.tensor([0, W - 1, (H - 1) * W, H * W - 1, W // 2, (H // 2) * W])
    choose[:, : len(corners)] = corners  # borders exercise the clamped taps
    return choose


@pytest.mark.parametrize(
    ("grid", "image_size"),
    [((4, 5), (56, 70)), ((3, 3), (10, 13)), ((16, 16), (224, 224))],
    ids=["patch14", "odd_factor", "agpose_224"],
)
def test_sampling_equals_full_resolution_interpolation(grid, image_size) -> None:
    tokens = torch.randn(2, 7, *grid)
    choose = random_choose(2, 300, *image_size)
    full = F.interpolate(tokens, size=image_size, mode="bilinear", align_corners=False)
    ref = torch.gather(full.flatten(2), 2, choose.unsqueeze(1).expand(-1, 7, -1))
    ours = sample_upsampled(tokens, choose, image_size)
    torch.testing.assert_close(ours, ref.transpose(1, 2), atol=1e-5, rtol=1e-5)  # ulp-level


def test_taps_weights_sum_to_one_and_indices_stay_in_grid() -> None:
    index, weight = bilinear_taps(random_choose(1, 500, 224, 224), (16, 16), (224, 224))
    torch.testing.assert_close(weight.sum(-1), torch.ones(1, 500))
    assert (weight >= 0).all() and index.min() >= 0 and index.max() < 256


@pytest.mark.parametrize("order", ["project_first", "sample_first"])
def test_projected_features_equal_agpose_upsample_then_project(order: str) -> None:
    torch.manual_seed(0)
    module = PointImageFeatures(384, 128, order=order)
    tokens = torch.randn(1, 384, 16, 16) * 3.0
    choose = random_choose(1, 1024, 224, 224)
    ref = agpose_reference(tokens, choose, (224, 224), module.proj.weight, module.proj.bias)
    ours = module(tokens, choose, (224, 224))
    assert ours.shape == (1, 1024, 128)
    torch.testing.assert_close(ours, ref, atol=2e-5, rtol=1e-5)


@pytest.mark.parametrize("order", ["project_first", "sample_first"])
def test_gradients_equal_reference(order: str) -> None:
    torch.manual_seed(1)
    module = PointImageFeatures(12, 5, order=order)
    tokens = torch.randn(2, 12, 3, 4, requires_grad=True)
    choose = random_choose(2, 40, 42, 56)
    target = torch.randn(2, 40, 5)
    loss = (module(tokens, choose, (42, 56)) * target).sum()
    grads = torch.autograd.grad(loss, [tokens, module.proj.weight, module.proj.bias])
    ref_loss = (
        agpose_reference(tokens, choose, (42, 56), module.proj.weight, module.proj.bias) * target
    ).sum()
    ref_grads = torch.autograd.grad(ref_loss, [tokens, module.proj.weight, module.proj.bias])
    for g, r in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(g, r, atol=1e-5, rtol=1e-5)


def test_out_of_image_indices_are_rejected() -> None:
    with pytest.raises(ValueError, match=r"\[0, 3136\) for a 56x56 image"):
        sample_upsampled(torch.zeros(1, 2, 4, 4), torch.tensor([[0, 3136]]), (56, 56))
    with pytest.raises(ValueError, match="order must be"):
        PointImageFeatures(4, order="gather_first")  # type: ignore[arg-type]
