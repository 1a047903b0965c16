"""Instance-adaptive keypoint detector: shapes, convex keypoints, heat map, gradients."""

from __future__ import annotations

import pytest
import torch

from gce.models.keypoints import KeypointDetector

TINY = KeypointDetector.Config(num_keypoints=8, dim=16, num_blocks=2, num_heads=2, dim_ffn=16)


@pytest.fixture
def batch() -> tuple[torch.Tensor, torch.Tensor]:
    torch.manual_seed(0)
    return torch.randn(2, 40, 3) * 0.1, torch.randn(2, 40, 16)


def test_shapes_and_convex_keypoints(batch: tuple[torch.Tensor, torch.Tensor]) -> None:
    points, feats = batch
    out = KeypointDetector(TINY)(points, feats)
    assert out.xyz.shape == (2, 8, 3)
    assert out.features.shape == (2, 8, 16)
    assert out.heatmap.shape == (2, 8, 40) and out.queries.shape == (2, 8, 16)
    torch.testing.assert_close(out.heatmap.sum(-1), torch.ones(2, 8))
    assert bool((out.heatmap >= 0).all())
    torch.testing.assert_close(out.xyz, out.heatmap @ points)
    torch.testing.assert_close(out.features, out.heatmap @ feats)
    low, high = points.min(1, keepdim=True).values, points.max(1, keepdim=True).values
    assert bool(((out.xyz >= low - 1e-6) & (out.xyz <= high + 1e-6)).all())


def test_heatmap_is_cosine_softmax_with_temperature(
    batch: tuple[torch.Tensor, torch.Tensor],
) -> None:
    points, feats = batch
    det = KeypointDetector(TINY)
    out = det(points, feats)
    cos = torch.nn.functional.cosine_similarity(
        out.queries.unsqueeze(2), feats.unsqueeze(1), dim=-1
    )
    torch.testing.assert_close(out.heatmap, torch.softmax(cos / 0.1, -1), atol=1e-5, rtol=1e-4)
    hot = KeypointDetector(KeypointDetector.Config(**{**TINY.__dict__, "temperature": 1.0}))
    hot.load_state_dict(det.state_dict())
    assert hot(points, feats).heatmap.max() < out.heatmap.max()


def test_gradients_reach_queries_features_and_points(
    batch: tuple[torch.Tensor, torch.Tensor],
) -> None:
    points, feats = (t.clone().requires_grad_() for t in batch)
    det = KeypointDetector(TINY)
    out = det(points, feats)
    (out.xyz.square().sum() + out.features.sum()).backward()
    for grad in (det.kpt_query.grad, feats.grad, points.grad):
        assert grad is not None and grad.abs().sum() > 0


def test_rejects_wrong_feature_width(batch: tuple[torch.Tensor, torch.Tensor]) -> None:
    points, _ = batch
    with pytest.raises(ValueError, match="point_features"):
        KeypointDetector(TINY)(points, torch.randn(2, 40, 15))


def test_paper_configuration_defaults() -> None:
    config = KeypointDetector.Config()
    assert (config.num_keypoints, config.dim, config.num_blocks, config.num_heads) == (
        96,
        256,
        4,
        4,
    )
    assert config.temperature == 0.1
