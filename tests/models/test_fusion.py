"""GCE fusion (paper eqs. 10-14) and the no-op fusion: contracts, residual form, gradients."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from gce.models.encoders.pointnet2 import PointNet2MSG
from gce.models.fusion import GCEFusion, GCEFusionConfig, GCEKeyFusion, GCEValueFusion, NoFusion
from gce.testing import check_fusion

TINY_GEOMETRY = {"name": "pointnet2_msg", **dataclasses.asdict(PointNet2MSG.Config.tiny())}


def tiny(**overrides) -> GCEFusionConfig:
    values = {
        "feature_dim": 32,
        "semantic_dim": 12,
        "geometry_dim": 16,
        "positional_dim": 8,
        "num_heads": 4,
        "geometry_encoder": TINY_GEOMETRY,
    }
    return GCEFusionConfig(**{**values, **overrides})


@pytest.mark.parametrize("fusion", [GCEKeyFusion, GCEValueFusion])
def test_gce_fusions_pass_the_contract(fusion) -> None:
    check_fusion(
        fusion, tiny(), name={GCEKeyFusion: "gce_key", GCEValueFusion: "gce_value"}[fusion]
    )


def test_switch_variants_pass_the_contract() -> None:
    check_fusion(GCEKeyFusion, tiny(use_geometry=False))
    check_fusion(GCEKeyFusion, tiny(semantic_dim=0))


def test_none_passes_features_through() -> None:
    check_fusion(NoFusion, NoFusion.Config(feature_dim=16), name="none")
    features = torch.randn(2, 5, 16)
    assert NoFusion(NoFusion.Config(16))(torch.randn(2, 5, 3), features, None, None) is features


def test_token_types_declared() -> None:
    assert GCEKeyFusion.prototype_tokens == "key" and GCEValueFusion.prototype_tokens == "value"
    assert NoFusion.prototype_tokens is None


def test_output_is_a_residual_that_depends_on_the_global_context() -> None:
    torch.manual_seed(0)
    fusion = GCEFusion(tiny()).eval()
    kpt_xyz, kpt = torch.randn(2, 6, 3) * 0.1, torch.randn(2, 6, 32)
    xyz, sem = torch.randn(2, 40, 3) * 0.1, torch.randn(2, 40, 12)
    out = fusion(kpt_xyz, kpt, xyz, sem)
    other = fusion(kpt_xyz, kpt, xyz, torch.randn(2, 40, 12))
    assert not torch.allclose(out, other)  # semantics reach the keypoints
    with torch.no_grad():
        fusion.cross_attention.out_proj.weight.zero_()
        fusion.cross_attention.out_proj.bias.zero_()
    torch.testing.assert_close(fusion(kpt_xyz, kpt, xyz, sem), kpt)  # F_gce = F_kpt + F_context


def test_gradients_reach_every_branch() -> None:
    fusion = GCEFusion(tiny()).train()
    kpt = torch.randn(2, 6, 32, requires_grad=True)
    out = fusion(
        torch.randn(2, 6, 3) * 0.1, kpt, torch.randn(2, 40, 3) * 0.1, torch.randn(2, 40, 12)
    )
    out.square().mean().backward()
    for name in (
        "semantic_adapter",
        "keypoint_position",
        "global_position",
        "projection",
        "geometry",
    ):
        grads = [p.grad for p in getattr(fusion, name).parameters()]
        assert grads and all(g is not None and torch.isfinite(g).all() for g in grads), name
    assert kpt.grad is not None


def test_invalid_configs_are_rejected() -> None:
    with pytest.raises(ValueError, match="geometry, semantics or both"):
        tiny(use_geometry=False, semantic_dim=0)
    with pytest.raises(ValueError, match="divisible"):
        tiny(num_heads=5)
    with pytest.raises(ValueError, match="returned no semantic"):
        GCEFusion(tiny())(torch.randn(1, 4, 3), torch.randn(1, 4, 32), torch.randn(1, 40, 3), None)
