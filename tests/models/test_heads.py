"""NOCS soft-argmax head, reconstructor and pose/size head: contracts and gradient stops."""

from __future__ import annotations

import dataclasses

import pytest
import torch
import torch.nn.functional as F

from gce.geometry.rotations import random_rotations
from gce.models.heads import (
    NOCSPredictor,
    PoseSizeEstimator,
    Reconstructor,
    bin_centres,
    ortho6d_to_matrix,
)

NOCS_TINY = NOCSPredictor.Config(
    dim=16, hidden=16, num_blocks=1, num_heads=2, dim_ffn=16, num_categories=3, bins=8
)
POSE_TINY = PoseSizeEstimator.Config(dim=16, hidden=16, bottleneck=8)
RECON_TINY = Reconstructor.Config(dim=16, hidden=16, points_per_keypoint=4)


def test_bin_centres_are_agpose_values() -> None:
    centres = bin_centres(64)
    assert centres[0].item() == -0.4921875 and centres[-1].item() == 0.4921875
    torch.testing.assert_close(centres[1:] - centres[:-1], torch.full((63,), 1 / 64))


def test_soft_argmax_returns_bin_centres_for_one_hot_logits() -> None:
    torch.manual_seed(0)
    head = NOCSPredictor(NOCS_TINY).eval()
    last = head.atten_mlp[4]
    torch.nn.init.zeros_(last.weight)
    bias = torch.full((3, 3, 8), -1e4)  # [category][axis][bin]
    chosen = torch.tensor([[1, 4, 7], [0, 2, 5], [6, 6, 3]])  # bins per (category, axis)
    for cat in range(3):
        for axis in range(3):
            bias[cat, axis, chosen[cat, axis]] = 1e4
    with torch.no_grad():
        last.bias.copy_(bias.flatten())
    category = torch.tensor([2, 0])
    nocs = head(torch.randn(2, 5, 16), category)
    centres = bin_centres(8)
    expected = centres[chosen[category]].unsqueeze(1).expand(2, 5, 3)
    torch.testing.assert_close(nocs, expected)


def test_category_selection_equals_agpose_index_select() -> None:
    torch.manual_seed(1)
    head = NOCSPredictor(NOCS_TINY).eval()
    feats, category = torch.randn(4, 5, 16), torch.tensor([0, 2, 1, 2])
    x = head.self_attn_layer(head.nocs_mlp(feats.transpose(1, 2)).transpose(1, 2))
    full = head.atten_mlp(x.transpose(1, 2)).view(4 * 3, 3 * 8, 5)
    picked = torch.index_select(full, 0, category + torch.arange(4) * 3).view(4, 3, 8, 5)
    probs = F.softmax(picked, dim=2).permute(0, 3, 1, 2)
    expected = (probs @ bin_centres(8).view(8, 1)).squeeze(-1)
    torch.testing.assert_close(head(feats, category), expected, atol=1e-6, rtol=1e-5)


def test_nocs_rejects_bad_categories() -> None:
    head = NOCSPredictor(NOCS_TINY)
    with pytest.raises(ValueError, match=r"\[0, 2\]"):
        head(torch.randn(2, 5, 16), torch.tensor([0, 3]))
    with pytest.raises(ValueError, match="batch"):
        head(torch.randn(2, 5, 16), torch.tensor([0]))


def test_ortho6d_returns_rotations_and_keeps_the_y_axis() -> None:
    torch.manual_seed(2)
    d6 = torch.randn(64, 6)
    rot = ortho6d_to_matrix(d6)
    eye = torch.eye(3).expand(64, 3, 3)
    torch.testing.assert_close(rot.transpose(1, 2) @ rot, eye, atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.linalg.det(rot), torch.ones(64), atol=1e-5, rtol=0)
    torch.testing.assert_close(rot[..., 1], F.normalize(d6[:, 3:], dim=-1))
    identity = ortho6d_to_matrix(torch.tensor([[2.0, 0, 0, 0, 3.0, 0]]))
    torch.testing.assert_close(identity[0], torch.eye(3))


def test_reconstructor_offsets_belong_to_their_keypoint() -> None:
    torch.manual_seed(3)
    kpt = torch.randn(2, 5, 3, requires_grad=True)
    recon, delta = Reconstructor(RECON_TINY)(kpt, torch.randn(2, 5, 16))
    assert recon.shape == delta.shape == (2, 20, 3)
    torch.testing.assert_close(recon - delta, kpt.detach().repeat_interleave(4, dim=1))
    recon.sum().backward()
    assert kpt.grad is not None and kpt.grad.abs().sum() > 0


def test_pose_head_contract_and_nocs_gradient_stop() -> None:
    torch.manual_seed(4)
    kpt, nocs, feats = (torch.randn(2, 5, c, requires_grad=True) for c in (3, 3, 16))
    rot, trans, size = PoseSizeEstimator(POSE_TINY)(kpt, nocs, feats)
    assert rot.shape == (2, 3, 3) and trans.shape == (2, 3) and size.shape == (2, 3)
    torch.testing.assert_close(torch.linalg.det(rot), torch.ones(2), atol=1e-5, rtol=0)
    (rot.sum() + trans.sum() + size.sum()).backward()
    assert nocs.grad is None
    assert kpt.grad is not None and kpt.grad.abs().sum() > 0
    assert feats.grad is not None and feats.grad.abs().sum() > 0

    nocs2 = nocs.detach().clone().requires_grad_()
    config = PoseSizeEstimator.Config(dim=16, hidden=16, bottleneck=8, detach_nocs=False)
    sum(t.sum() for t in PoseSizeEstimator(config)(kpt, nocs2, feats)).backward()
    assert nocs2.grad is not None and nocs2.grad.abs().sum() > 0


def test_pose_head_is_permutation_invariant_over_keypoints() -> None:
    torch.manual_seed(5)
    head = PoseSizeEstimator(POSE_TINY).eval()
    kpt, nocs, feats = (torch.randn(2, 6, c) for c in (3, 3, 16))
    perm = torch.randperm(6)
    for a, b in zip(
        head(kpt, nocs, feats), head(kpt[:, perm], nocs[:, perm], feats[:, perm]), strict=True
    ):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_batch_norm_head_passes_small_sample_differences_at_unit_scale() -> None:
    # Inputs that differ between samples by 1 % of their size (the collapse of
    # docs/ablation.md#why-the-yaw-comes-late): the normalised head's pooled features still
    # vary across the batch with unit std per channel, the AG-Pose head's barely at all.
    torch.manual_seed(6)
    common = torch.randn(1, 6, 3 + 3 + 16)
    inputs = common + 0.01 * torch.randn(8, 6, 3 + 3 + 16)
    kpt, nocs, feats = inputs.split((3, 3, 16), dim=2)
    spreads = {}
    for norm in ("none", "batch"):
        head = PoseSizeEstimator(dataclasses.replace(POSE_TINY, norm=norm)).train()
        pooled: list[torch.Tensor] = []
        head.pooled_norm.register_forward_hook(lambda _m, _i, out, seen=pooled: seen.append(out))
        rot, _, _ = head(kpt, nocs, feats)
        torch.testing.assert_close(torch.linalg.det(rot), torch.ones(8), atol=1e-5, rtol=0)
        spreads[norm] = pooled[0].std(dim=0, unbiased=False)
    # BatchNorm's eps takes a little off variances this small; every channel stays near 1.
    assert bool(((spreads["batch"] > 0.9) & (spreads["batch"] < 1.01)).all())
    assert spreads["none"].max() < 0.05


def test_pose_head_norm_none_keeps_agpose_parameter_names() -> None:
    names = set(PoseSizeEstimator(POSE_TINY).state_dict())
    assert "pose_mlp2.2.weight" in names and not any("running_mean" in n for n in names)
    with pytest.raises(ValueError, match="norm must be"):
        PoseSizeEstimator(dataclasses.replace(POSE_TINY, norm="layer"))  # type: ignore[arg-type]


def test_procrustes_residual_starts_from_the_nocs_to_keypoint_rotation() -> None:
    # A zero correction returns the closed-form rotation of the NOCS onto the keypoints, so
    # correct keypoint NOCS give the pose's rotation before the head has learned anything.
    g = torch.Generator().manual_seed(7)
    rotation = random_rotations(3, generator=g)
    nocs = torch.rand(3, 6, 3, generator=g) - 0.5
    kpt = 0.2 * nocs @ rotation.transpose(1, 2)
    feats = torch.randn(3, 6, 16, generator=g)
    config = dataclasses.replace(POSE_TINY, rotation="procrustes_residual")
    head = PoseSizeEstimator(config).eval()
    last = head.rotation_estimator[-1]
    assert isinstance(last, torch.nn.Linear)
    torch.nn.init.zeros_(last.weight)
    torch.nn.init.zeros_(last.bias)
    predicted, _, _ = head(kpt, nocs, feats)
    torch.testing.assert_close(predicted, rotation, atol=1e-5, rtol=0)
    with torch.no_grad():
        last.bias.copy_(
            torch.tensor([0.0, 0.0, 0.0, -1.0, 0.0, 0.0])
        )  # y_raw (0,1,0) -> (-1,1,0)/√2
    turned, _, _ = head(kpt, nocs, feats)
    assert (turned - rotation).abs().max() > 0.1
