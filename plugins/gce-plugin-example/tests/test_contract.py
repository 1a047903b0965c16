"""The example plugin's components pass gce's plugin contract and are found by name."""

from __future__ import annotations

import torch

from gce.registry import get_registry
from gce.testing import check_fusion, check_point_encoder
from gce_plugin_example.encoder import PointMLPLite
from gce_plugin_example.fusion import GatedPoolFusion


def test_fusion_contract() -> None:
    check_fusion(
        GatedPoolFusion,
        GatedPoolFusion.Config(feature_dim=32, global_feature_dim=8, hidden_dim=16),
        name="gated_pool",
    )


def test_encoder_contract() -> None:
    check_point_encoder(
        PointMLPLite, PointMLPLite.Config(in_features=2, out_dim=24), name="pointmlp_lite"
    )


def test_fusion_starts_near_identity() -> None:
    fusion = GatedPoolFusion(GatedPoolFusion.Config(feature_dim=16, hidden_dim=8)).eval()
    keypoint_features = torch.randn(2, 5, 16)
    out = fusion(torch.randn(2, 5, 3), keypoint_features, torch.randn(2, 7, 3), None)
    assert (out - keypoint_features).abs().max() < 0.1 * keypoint_features.abs().max()


def test_registry_reports_distribution() -> None:
    info = get_registry().info("gce.fusions", "gated_pool")
    assert info.distribution == "gce-plugin-example"
    assert info.version == "0.2.0"
