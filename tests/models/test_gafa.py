"""GAFA: shape contract, equality with the literal AG-Pose evaluation, gradient stops, kNN."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from gce.models.gafa import GAFABlock, GeometricAwareFeatureAggregator

TINY = GeometricAwareFeatureAggregator.Config(dim=16, neighbours=(4, 6))


def _literal_block(block: GAFABlock, kpt_f, kpt_xyz, pts_f, pts) -> torch.Tensor:
    """AG-Pose's GAFA_block.forward, evaluated term by term."""
    dist = torch.norm(kpt_xyz.unsqueeze(2) - pts.unsqueeze(1), dim=3)
    idx = dist.argsort(dim=-1, stable=True)[:, :, : block.k]
    b = torch.arange(pts.shape[0]).view(-1, 1, 1)
    knn_xyz, knn_f = pts[b, idx], pts_f[b, idx]
    pre = kpt_f
    query = block.fc_in(kpt_f.transpose(1, 2))
    pos = block.fc_delta(kpt_xyz.unsqueeze(2) - knn_xyz)
    knn_f = block.fc_delta_1(torch.cat([knn_f, pos], dim=-1))
    sim = F.cosine_similarity(
        query.transpose(1, 2).unsqueeze(2).repeat(1, 1, block.k, 1), knn_f, dim=-1
    )
    sim = F.softmax(sim / block.tau, dim=2)
    x = F.relu(torch.matmul(sim.unsqueeze(2), knn_f).squeeze(2) + pre)
    pre = x
    pos_l = block.fc_delta_abs(kpt_xyz) + block.fc_delta_l(
        kpt_xyz.unsqueeze(2) - kpt_xyz.unsqueeze(1)
    ).mean(dim=2)
    glob = x.mean(dim=1, keepdim=True).transpose(1, 2).repeat(1, 1, x.shape[1])
    x = block.fuse_mlp(torch.cat([x.transpose(1, 2), glob, pos_l.transpose(1, 2)], dim=1))
    x = F.relu(x.transpose(1, 2) + pre)
    return F.relu(x + block.out_mlp(x))


@pytest.fixture
def inputs() -> tuple[torch.Tensor, ...]:
    torch.manual_seed(0)
    pts = torch.rand(2, 30, 3) * 0.2 - 0.1
    return torch.randn(2, 5, 16), pts[:, :5] + 0.003, torch.randn(2, 30, 16), pts


def test_shape_contract_and_block_layout(inputs: tuple[torch.Tensor, ...]) -> None:
    gafa = GeometricAwareFeatureAggregator(TINY)
    assert [block.k for block in gafa.GAFA_blocks] == [4, 6]
    assert gafa(*inputs).shape == (2, 5, 16)


@pytest.mark.parametrize("train", [False, True])
def test_equals_literal_agpose_evaluation(inputs: tuple[torch.Tensor, ...], train: bool) -> None:
    gafa = GeometricAwareFeatureAggregator(TINY).train(train)
    kpt_f, kpt_xyz, pts_f, pts = inputs
    expected = kpt_f
    for block in gafa.GAFA_blocks:
        expected = _literal_block(block, expected, kpt_xyz, pts_f, pts)
    torch.testing.assert_close(gafa(*inputs), expected, atol=1e-5, rtol=1e-4)


def test_keypoint_positions_are_detached_features_are_not(
    inputs: tuple[torch.Tensor, ...],
) -> None:
    kpt_f, kpt_xyz, pts_f, pts = (t.clone().requires_grad_() for t in inputs)
    GeometricAwareFeatureAggregator(TINY)(kpt_f, kpt_xyz, pts_f, pts).sum().backward()
    assert kpt_xyz.grad is None
    assert kpt_f.grad is not None and kpt_f.grad.abs().sum() > 0
    assert pts_f.grad is not None and pts_f.grad.abs().sum() > 0

    kpt_xyz2 = inputs[1].clone().requires_grad_()
    config = GeometricAwareFeatureAggregator.Config(
        dim=16, neighbours=(4, 6), detach_keypoints=False
    )
    GeometricAwareFeatureAggregator(config)(
        inputs[0], kpt_xyz2, inputs[2], inputs[3]
    ).sum().backward()
    assert kpt_xyz2.grad is not None and kpt_xyz2.grad.abs().sum() > 0


def test_output_does_not_depend_on_point_order(inputs: tuple[torch.Tensor, ...]) -> None:
    gafa = GeometricAwareFeatureAggregator(TINY).eval()
    kpt_f, kpt_xyz, pts_f, pts = inputs
    perm = torch.randperm(pts.shape[1])
    torch.testing.assert_close(
        gafa(kpt_f, kpt_xyz, pts_f[:, perm], pts[:, perm]), gafa(*inputs), atol=1e-5, rtol=1e-4
    )


def test_only_the_k_nearest_points_matter(inputs: tuple[torch.Tensor, ...]) -> None:
    config = GeometricAwareFeatureAggregator.Config(dim=16, neighbours=(3,))
    gafa = GeometricAwareFeatureAggregator(config).eval()
    kpt_f, kpt_xyz, pts_f, pts = inputs
    far = torch.cat([pts, torch.full((2, 4, 3), 5.0)], dim=1)
    far_f = torch.cat([pts_f, torch.randn(2, 4, 16)], dim=1)
    torch.testing.assert_close(gafa(kpt_f, kpt_xyz, far_f, far), gafa(*inputs))


def test_rejects_fewer_points_than_neighbours(inputs: tuple[torch.Tensor, ...]) -> None:
    kpt_f, kpt_xyz, pts_f, pts = inputs
    with pytest.raises(ValueError, match="at least 6 points"):
        GeometricAwareFeatureAggregator(TINY)(kpt_f, kpt_xyz, pts_f[:, :5], pts[:, :5])


@pytest.mark.parametrize("train", [False, True])
def test_keypoint_chunks_compute_the_same_block(
    inputs: tuple[torch.Tensor, ...], train: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Chunked pair and neighbour tensors (a few keypoints at a time) give the literal block."""
    import gce.models.chunking as chunking

    gafa = GeometricAwareFeatureAggregator(TINY).train(train)
    kpt_f, kpt_xyz, pts_f, pts = inputs
    expected = kpt_f
    for block in gafa.GAFA_blocks:
        expected = _literal_block(block, expected, kpt_xyz, pts_f, pts)
    monkeypatch.setattr(chunking, "CHUNK_FLOATS", 2 * 2 * 6 * 16)  # 2 keypoints a chunk
    torch.testing.assert_close(gafa(*inputs), expected, atol=1e-5, rtol=1e-4)
