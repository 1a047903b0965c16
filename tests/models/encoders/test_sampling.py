"""Shared point sampling: one plan per cloud and configuration, equal outputs."""

from __future__ import annotations

import pytest
import torch

from gce.models.encoders import pointnet2 as pointnet2_module
from gce.models.encoders.pointnet2 import PointNet2MSG
from gce.models.encoders.sampling import shared_point_sampling
from gce.models.shape_regressor import ShapeRegressor

Config = PointNet2MSG.Config


def cloud(batch: int = 4, n: int = 64) -> torch.Tensor:
    torch.manual_seed(0)
    return torch.randn(batch, n, 3) * 0.05


def test_a_plan_is_made_once_per_equal_cloud_inside_a_scope() -> None:
    encoder = PointNet2MSG(Config.tiny())
    xyz = cloud()
    with shared_point_sampling():
        first = encoder.sample(xyz)
        assert encoder.sample(xyz.clone()) is first
        assert encoder.sample(xyz + 1e-3) is not first
        other = PointNet2MSG(Config.tiny(npoints=(16, 8)))
        assert other.sample(xyz) is not first
    assert encoder.sample(xyz) is not encoder.sample(xyz)  # no scope, no sharing


def test_a_cloud_with_gradient_is_not_shared() -> None:
    encoder = PointNet2MSG(Config.tiny())
    xyz = cloud().requires_grad_()
    with shared_point_sampling():
        assert encoder.sample(xyz) is not encoder.sample(xyz)


def test_a_plan_of_another_configuration_is_refused() -> None:
    xyz = cloud()
    plan = PointNet2MSG(Config.tiny(npoints=(16, 8))).sample(xyz)
    with pytest.raises(ValueError, match="sampling plan was made for"):
        PointNet2MSG(Config.tiny())(xyz, None, plan=plan)


def test_per_category_encoders_share_one_batch_sampling(monkeypatch: pytest.MonkeyPatch) -> None:
    torch.manual_seed(1)
    regressor = ShapeRegressor(lambda: PointNet2MSG(Config.tiny()), 3, 2).eval()
    xyz, category = cloud(6), torch.tensor([0, 2, 0, 1, 2, 2])
    expected = torch.zeros(6, regressor.encoders[0].out_dim)
    for k in range(3):
        rows = (category == k).nonzero(as_tuple=True)[0]
        expected[rows] = regressor.encoders[k](xyz[rows], None).amax(1)
    calls = []
    fps = pointnet2_module.farthest_point_sample_with_table
    monkeypatch.setattr(
        pointnet2_module,
        "farthest_point_sample_with_table",
        lambda *a, **k: calls.append(a[0].shape[0]) or fps(*a, **k),
    )
    with torch.no_grad():
        feature = regressor.encode(xyz, category)
    torch.testing.assert_close(feature, expected, atol=1e-6, rtol=1e-5)
    assert calls == [6, 6]  # one FPS chain per level over the whole batch, not one per category
