"""The stage-2 shape-code regressor: shapes, positivity, prototype start, per-category heads."""

from __future__ import annotations

import pytest
import torch

from gce.models.encoders.pointnet2 import PointNet2MSG
from gce.models.shape_regressor import CategoryLinear, ShapeRegressor
from gce.ssr.stage2_artifact import build_regressor
from helpers.synthetic_shapes import TINY_ENCODER, partial_clouds


def _regressor(shared: bool = False, parametrisation: str = "exp") -> ShapeRegressor:
    torch.manual_seed(0)
    return ShapeRegressor(
        lambda: PointNet2MSG(PointNet2MSG.Config.tiny()), 3, 4, (16,), parametrisation, shared
    )


@pytest.mark.parametrize("parametrisation", ["exp", "softplus"])
def test_untrained_regressor_predicts_the_prototype_codes(parametrisation: str) -> None:
    codes, scale = _regressor(parametrisation=parametrisation)(
        partial_clouds(4), torch.tensor([0, 1, 2, 1])
    )
    assert codes.shape == (4, 4) and scale.shape == (4, 3)
    assert torch.equal(codes, torch.zeros(4, 4))  # a = 0, s = 1: U = c, the mean shape
    assert torch.allclose(scale, torch.ones(4, 3))


def test_scale_is_positive_for_any_head_weights() -> None:
    regressor = _regressor()
    with torch.no_grad():
        for parameter in regressor.scale_head.parameters():
            parameter.normal_(0, 0.5)
    _, scale = regressor(partial_clouds(4), torch.tensor([0, 1, 2, 0]))
    assert bool((scale > 0).all())


@pytest.mark.parametrize("shared", [False, True])
def test_each_sample_uses_its_category_heads_and_a_mixed_batch_equals_single_runs(
    shared: bool,
) -> None:
    regressor = _regressor(shared=shared)
    with torch.no_grad():
        for parameter in regressor.parameters():
            parameter.normal_(0, 0.3)
    regressor.eval()
    points, category = partial_clouds(4), torch.tensor([2, 0, 1, 0])
    codes, scale = regressor(points, category)
    for row in range(4):
        alone = regressor(points[row : row + 1], category[row : row + 1])
        assert torch.allclose(alone[0][0], codes[row], atol=1e-5)
        assert torch.allclose(alone[1][0], scale[row], atol=1e-5)
    # changing category 1's weights leaves the other categories' outputs alone
    with torch.no_grad():
        regressor.code_head.layers[-1].weight[1].add_(1.0)
        if not shared:
            next(regressor.encoders[1].parameters()).add_(1.0)
    again, _ = regressor(points, category)
    keep = category != 1
    assert torch.allclose(again[keep], codes[keep], atol=1e-6)
    assert not torch.allclose(again[~keep], codes[~keep])
    assert len(regressor.encoders) == (1 if shared else 3)


def test_category_linear_matches_a_per_category_linear_layer() -> None:
    layer = CategoryLinear(2, 5, 3)
    x, category = torch.randn(4, 5), torch.tensor([1, 0, 1, 1])
    expected = torch.stack(
        [x[b] @ layer.weight[c].T + layer.bias[c] for b, c in enumerate(category.tolist())]
    )
    assert torch.allclose(layer(x, category), expected, atol=1e-6)


def test_bad_inputs_raise() -> None:
    regressor = _regressor()
    with pytest.raises(ValueError, match="category ids"):
        regressor(partial_clouds(2), torch.tensor([0, 3]))
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        regressor(torch.zeros(2, 64, 2), torch.tensor([0, 1]))
    with pytest.raises(ValueError, match="scale_parametrisation"):
        ShapeRegressor(lambda: PointNet2MSG(PointNet2MSG.Config.tiny()), 2, 3, (8,), "relu")


def test_built_from_a_recipe_node_through_the_registry() -> None:
    regressor = build_regressor(TINY_ENCODER, 2, 5, (8, 8), "exp", True)
    (encoder,) = regressor.encoders
    assert isinstance(encoder, PointNet2MSG)
    assert encoder.config == PointNet2MSG.Config.tiny()
    codes, scale = regressor(partial_clouds(2), torch.tensor([0, 1]))
    assert codes.shape == (2, 5) and scale.shape == (2, 3)
