"""The assembled GCE-Pose network: shapes, frames, gradient stops, fusion wiring."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from gce.models.encoders.demo import RandomViTDemo
from gce.models.encoders.pointnet2 import PointNet2MSG
from gce.models.fusion import GCEFusionConfig, GCEKeyFusion, NoFusion
from gce.models.gce_pose import GCEPoseNet, NetworkConfig
from gce.models.priors import InstanceSemanticPrior, NoPrior, PriorConfig

TINY = NetworkConfig(
    feature_dim=32,
    image_feature_dim=16,
    num_keypoints=8,
    attention_ffn=32,
    detector_blocks=1,
    gafa_neighbours=(4,),
    nocs_hidden=32,
    nocs_blocks=1,
    nocs_bins=16,
    reconstructor_hidden=32,
    points_per_keypoint=2,
    pose_hidden=32,
    pose_bottleneck=16,
)
POINTS = dataclasses.asdict(PointNet2MSG.Config.tiny())


def network(prior: str = "none") -> GCEPoseNet:
    torch.manual_seed(0)
    image = RandomViTDemo(RandomViTDemo.Config(embed_dim=24, depth=1, num_heads=2, image_size=56))
    points = PointNet2MSG(PointNet2MSG.Config.tiny())
    if prior == "none":
        return GCEPoseNet(
            TINY, 3, image, points, NoPrior(PriorConfig()), NoFusion(NoFusion.Config(32)), "value"
        )
    fusion = GCEKeyFusion(
        GCEFusionConfig(
            feature_dim=32,
            semantic_dim=8,
            geometry_dim=16,
            positional_dim=8,
            geometry_encoder={"name": "pointnet2_msg", **POINTS},
        )
    )
    return GCEPoseNet(
        TINY, 3, image, points, InstanceSemanticPrior(PriorConfig(semantic_dim=8)), fusion, "value"
    )


def inputs(batch: int = 2, n: int = 64) -> dict[str, torch.Tensor]:
    points = torch.randn(batch, n, 3) * 0.05 + torch.tensor([0.1, -0.2, 0.8])
    return {
        "points": points,
        "center": points.mean(dim=1),
        "image": torch.randn(batch, 3, 56, 56),
        "choose": torch.randint(0, 56 * 56, (batch, n)),
        "category": torch.tensor([0, 2]),
    }


@pytest.mark.parametrize("prior", ["none", "instance_semantic"])
def test_output_shapes_and_frame(prior: str) -> None:
    out = network(prior).eval()(**inputs())
    assert out.keypoints.shape == (2, 8, 3) and out.keypoint_nocs.shape == (2, 8, 3)
    assert out.reconstruction.shape == (2, 16, 3) and out.rotation.shape == (2, 3, 3)
    assert out.translation.shape == (2, 3) and out.size.shape == (2, 3)
    batch = inputs()
    # keypoints are convex combinations of the observed points: same frame as the input
    assert (out.keypoints - batch["center"][:, None]).abs().max() < 0.5
    eye = torch.eye(3).expand(2, 3, 3)
    torch.testing.assert_close(out.rotation @ out.rotation.transpose(1, 2), eye, atol=1e-5, rtol=0)


def test_translation_follows_the_centre() -> None:
    net = network().eval()
    batch = inputs()
    shifted = dict(batch, points=batch["points"] + 1.0, center=batch["center"] + 1.0)
    a, b = net(**batch), net(**shifted)
    torch.testing.assert_close(b.translation, a.translation + 1.0)
    torch.testing.assert_close(b.keypoints, a.keypoints + 1.0)


def test_frozen_image_encoder_gets_no_gradient_and_heads_do() -> None:
    net = network("instance_semantic").train()
    out = net(**inputs())
    (
        out.rotation.sum()
        + out.translation.sum()
        + out.keypoint_nocs.sum()
        + out.reconstruction.sum()
    ).backward()
    assert all(p.grad is None for p in net.image_encoder.parameters())
    for name in (
        "feature_mlp",
        "point_encoder",
        "IAKD",
        "GAFA",
        "fusion",
        "nocs_predictor",
        "estimator",
        "reconstructor",
    ):
        grads = [p.grad for p in getattr(net, name).parameters() if p.requires_grad]
        assert any(g is not None and g.abs().sum() > 0 for g in grads), name


def test_prior_sees_the_unaugmented_cloud() -> None:
    net = network("instance_semantic").eval()
    seen = {}

    def record(module, args, output) -> None:
        seen["xyz"] = args[0]

    net.prior.register_forward_hook(record)
    batch = inputs()
    observed = batch["points"] * 1.1
    net(**batch, observed=observed)
    torch.testing.assert_close(seen["xyz"], observed - batch["center"][:, None])


def test_mismatched_widths_are_explained() -> None:
    image = RandomViTDemo(RandomViTDemo.Config(embed_dim=24, depth=1, num_heads=2, image_size=56))
    points = PointNet2MSG(PointNet2MSG.Config.tiny())
    with pytest.raises(ValueError, match="point encoder outputs 16 channels"):
        GCEPoseNet(
            NetworkConfig(), 3, image, points, NoPrior(PriorConfig()), NoFusion(NoFusion.Config())
        )
    with pytest.raises(ValueError, match="set the fusion's feature_dim to 32"):
        GCEPoseNet(TINY, 3, image, points, NoPrior(PriorConfig()), NoFusion(NoFusion.Config()))


def test_bf16_autocast_training_step_is_finite_and_close_to_float32() -> None:
    """What ``trainer.precision: bf16-mixed`` runs on a CPU: the full network under autocast."""
    net = network("instance_semantic").train()
    batch = inputs()
    reference = net(**batch)
    with torch.autocast(device_type="cpu", dtype=torch.bfloat16):
        out = net(**batch)
        loss = out.rotation.sum() + out.translation.sum() + out.keypoint_nocs.sum()
    loss.backward()
    grads = [p.grad for p in net.parameters() if p.requires_grad and p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    # bf16 keeps ~3 significant digits: the outputs move, but not far
    torch.testing.assert_close(out.translation.float(), reference.translation, atol=0.05, rtol=0)
