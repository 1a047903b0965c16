"""Pose losses: zero / positive where they must be, τ-terms alive on realistic batches, variants."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from gce.errors import RecipeError
from gce.geometry.rotations import canonicalize_symmetric_y, random_rotations, rotation_about_y
from gce.models.gafa import GeometricAwareFeatureAggregator
from gce.models.heads import NOCSPredictor, PoseSizeEstimator, Reconstructor
from gce.models.keypoints import KeypointDetector
from gce.models.losses import (
    DEFAULT_WEIGHTS,
    PoseLoss,
    PosePrediction,
    PoseTarget,
    chamfer_two_way,
    check_finite,
    diversity_hinge,
    diversity_linear,
    object_aware_mask,
    to_nocs,
)


def _box_surface(extents: torch.Tensor, n: int, gen: torch.Generator) -> torch.Tensor:
    """``n`` points uniformly on the surface of a centred box with the given extents (3,)."""
    a, b, c = extents.tolist()
    areas = torch.tensor([b * c, b * c, a * c, a * c, a * b, a * b])
    face = torch.multinomial(areas, n, replacement=True, generator=gen)
    pts = (torch.rand(n, 3, generator=gen) - 0.5) * extents
    axis, sign = face // 2, (face % 2) * 2 - 1
    pts[torch.arange(n), axis] = sign * extents[axis] / 2
    return pts


def _synthetic_batch(batch: int = 4, n: int = 256, outliers: int = 48, seed: int = 0):
    """Boxes of random metric size and pose, observed with noise and background outliers.

    Returns ``(target, object_flags (B, N) bool)``; the model is the box surface in NOCS units.
    """
    gen = torch.Generator().manual_seed(seed)
    sizes = torch.rand(batch, 3, generator=gen) * 0.25 + 0.05
    rotations = random_rotations(batch, generator=gen)
    translations = torch.cat(
        [
            torch.rand(batch, 2, generator=gen) * 0.4 - 0.2,
            torch.rand(batch, 1, generator=gen) + 0.5,
        ],
        dim=1,
    )
    points, models, flags = [], [], []
    for i in range(batch):
        diag = sizes[i].norm()
        unit = sizes[i] / diag  # NOCS extents
        models.append(_box_surface(unit, 1024, gen))
        obj = _box_surface(unit, n - outliers, gen)
        direction = torch.nn.functional.normalize(torch.randn(outliers, 3, generator=gen), dim=-1)
        shell = direction * (0.75 + 0.25 * torch.rand(outliers, 1, generator=gen))  # > τ1 away
        nocs = torch.cat([obj, shell])
        cam = (nocs * diag) @ rotations[i].T + translations[i]
        points.append(cam + 0.001 * torch.randn(n, 3, generator=gen))
        flags.append(torch.arange(n) < n - outliers)
    target = PoseTarget(
        points=torch.stack(points),
        rotation=rotations,
        translation=translations,
        size=sizes,
        model=torch.stack(models),
    )
    return target, torch.stack(flags)


def _prediction_from(target: PoseTarget, keypoints: torch.Tensor) -> PosePrediction:
    """GT pose, NOCS of the keypoints under it, reconstruction = the keypoints."""
    return PosePrediction(
        keypoints=keypoints,
        keypoint_nocs=to_nocs(keypoints, target.rotation, target.translation, target.size),
        reconstruction=keypoints,
        rotation=target.rotation,
        translation=target.translation,
        size=target.size,
        reconstruction_delta=torch.zeros_like(keypoints),
    )


def test_object_aware_mask_keeps_object_points_and_drops_outliers() -> None:
    target, flags = _synthetic_batch()
    mask = object_aware_mask(
        target.points, target.model, target.rotation, target.translation, target.size, 0.1
    )
    assert torch.equal(mask, flags)


def test_realistic_batch_keeps_both_tau_terms_alive() -> None:
    target, flags = _synthetic_batch(seed=1)
    gen = torch.Generator().manual_seed(2)
    idx = torch.stack([torch.randperm(int(f.sum()), generator=gen)[:96] for f in flags])
    kpts = torch.gather(target.points, 1, idx.unsqueeze(-1).expand(-1, -1, 3))
    kpts = (kpts + 0.003 * torch.randn(kpts.shape, generator=gen)).requires_grad_()
    terms = PoseLoss()(_prediction_from(target, kpts), target)
    saturated = 0.2 * 96 * 95
    assert 0 < terms["div"].item() < 0.5 * saturated
    assert 0 < terms["ocd"].item() < 0.01  # a few mm: keypoints sit near P*
    mask = object_aware_mask(
        target.points, target.model, target.rotation, target.translation, target.size
    )
    assert 0.0 < mask.float().mean().item() < 1.0  # τ1 neither keeps nor drops everything
    terms["div"].backward()
    assert kpts.grad is not None and kpts.grad.abs().sum() > 0


def test_ocd_is_zero_on_object_points_and_positive_on_outliers() -> None:
    target, flags = _synthetic_batch(seed=3)
    on_object = target.points[:, :8]
    assert PoseLoss()(_prediction_from(target, on_object), target)["ocd"].item() < 1e-7
    outliers = target.points[:, -8:]
    assert flags[:, -8:].any() == torch.tensor(False)
    ocd = PoseLoss()(_prediction_from(target, outliers), target)["ocd"].item()
    assert ocd > 0.01  # outliers lie ≥ 0.25 NOCS units (≥ 1.4 cm here) from P*
    assert PoseLoss()(_prediction_from(target, outliers), target)["rec"].item() == pytest.approx(
        ocd
    )


def test_diversity_zero_when_spread_positive_when_coincident() -> None:
    grid = torch.stack(torch.meshgrid(*[torch.arange(3.0)] * 3, indexing="ij"), -1).view(1, 27, 3)
    assert diversity_hinge(grid * 0.21, 0.2, "sum").item() == 0.0
    together = torch.zeros(1, 5, 3)
    assert diversity_hinge(together, 0.2, "sum").item() == pytest.approx(0.2 * 5 * 4)
    assert diversity_hinge(together, 0.2, "mean").item() == pytest.approx(0.2)
    assert diversity_linear(torch.zeros(1, 5, 3), 0.01).item() == pytest.approx(1.0)
    assert diversity_linear(grid * 0.011, 0.01).item() == 0.0
    pair = torch.tensor([[[0.0, 0, 0], [0.005, 0, 0]]])
    assert diversity_linear(pair, 0.01).item() == pytest.approx(0.5)


def test_paper_diversity_is_read_in_nocs_units() -> None:
    target, _ = _synthetic_batch(batch=2, seed=4)
    spacing = 0.15 * target.size.norm(dim=-1)  # 0.15 NOCS units: inside τ2 = 0.2
    kpts = target.translation.unsqueeze(1) + torch.stack(
        [torch.zeros(2, 3), spacing.unsqueeze(-1) * torch.tensor([1.0, 0, 0])], dim=1
    )
    div = PoseLoss()(_prediction_from(target, kpts), target)["div"]
    assert div.item() == pytest.approx(2 * 0.05, abs=1e-5)


def test_perfect_prediction_has_zero_pose_and_nocs_terms() -> None:
    target, _ = _synthetic_batch(batch=2, seed=5)
    for variant in ("paper", "agpose"):
        terms = PoseLoss(PoseLoss.Config(variant=variant))(
            _prediction_from(target, target.points[:, :16]), target
        )
        assert terms["pose"].item() < 1e-6 and terms["nocs"].item() < 1e-10


def test_nocs_target_moves_with_the_keypoints() -> None:
    target, _ = _synthetic_batch(batch=2, seed=6)
    kpts = target.points[:, :6].clone().requires_grad_()
    pred = _prediction_from(target, kpts)._replace(keypoint_nocs=torch.zeros(2, 6, 3))
    PoseLoss()(pred, target)["nocs"].backward()
    assert kpts.grad is not None and kpts.grad.abs().sum() > 0


def test_pose_rotation_distances_of_both_variants() -> None:
    target, _ = _synthetic_batch(batch=1, seed=7)
    turned = target.rotation @ rotation_about_y(torch.tensor([math.pi / 2]))
    pred = _prediction_from(target, target.points[:, :4])._replace(rotation=turned)
    paper = PoseLoss()(pred, target)["pose_rotation"].item()
    agpose = PoseLoss(PoseLoss.Config(variant="agpose"))(pred, target)["pose_rotation"].item()
    assert paper == pytest.approx(2.0, abs=1e-5)  # ‖R - R R_y(90°)‖_F = 2
    assert agpose == pytest.approx(2 * math.sqrt(2) / 3, abs=1e-5)  # mean column distance


def test_symmetric_labels_are_canonicalised_about_y() -> None:
    target, _ = _synthetic_batch(batch=2, seed=8)
    spun = target._replace(rotation=target.rotation @ rotation_about_y(torch.tensor([0.7, -1.9])))
    pred = _prediction_from(target, target.points[:, :4])
    pred = pred._replace(rotation=canonicalize_symmetric_y(target.rotation))
    sym = spun._replace(symmetric=torch.tensor([True, True]))
    assert PoseLoss()(pred, sym)["pose_rotation"].item() < 1e-5
    assert (
        PoseLoss()(pred, spun._replace(symmetric=torch.tensor([False, False])))[
            "pose_rotation"
        ].item()
        > 0.1
    )


def test_agpose_recon_is_two_way_and_masked_only_when_object_aware() -> None:
    target, flags = _synthetic_batch(batch=2, seed=9)
    recon = target.points[:, :100]
    one_way = chamfer_two_way(target.points, recon, flags)
    assert one_way.max().item() < 0.01  # recon covers part of P*: both directions small-ish
    unmasked = chamfer_two_way(target.points, recon)
    assert bool((unmasked > one_way).all())  # outliers are far from the reconstruction
    pred = _prediction_from(target, recon)
    aware = PoseLoss(PoseLoss.Config(variant="agpose"))(pred, target)
    blind = PoseLoss(PoseLoss.Config(variant="agpose", object_aware=False))(pred, target)
    torch.testing.assert_close(aware["recon"], one_way.mean())
    torch.testing.assert_close(blind["recon"], unmasked.mean())
    torch.testing.assert_close(aware["cd"], blind["cd"])  # the keypoint term is never masked
    assert set(aware) - {"total", "pose_rotation", "pose_translation", "pose_size"} == set(
        DEFAULT_WEIGHTS["agpose"]
    )


def test_empty_object_mask_contributes_zero_and_keeps_gradients_finite() -> None:
    target, flags = _synthetic_batch(batch=2, seed=10)
    mask = flags.clone()
    mask[1] = False
    kpts = target.points[:, -5:].clone().requires_grad_()  # outliers: positive distances
    for variant in ("paper", "agpose"):
        pred = _prediction_from(target, kpts)
        terms = PoseLoss(PoseLoss.Config(variant=variant))(pred, target._replace(mask=mask))
        check_finite(terms)
        terms["total"].backward()
        assert torch.isfinite(kpts.grad).all()
        kpts.grad = None
    alone = PoseLoss()(pred, target._replace(mask=flags))
    half = PoseLoss()(pred, target._replace(mask=mask))
    single = PoseLoss()(
        PosePrediction(*(t[:1] if t is not None else None for t in pred)),
        PoseTarget(*(t[:1] if t is not None else None for t in target._replace(mask=flags))),
    )
    torch.testing.assert_close(half["ocd"], single["ocd"] / 2)
    assert alone["ocd"] > half["ocd"]


def test_weights_total_and_config_errors() -> None:
    target, _ = _synthetic_batch(batch=2, seed=11)
    pred = _prediction_from(target, target.points[:, :6] + 0.01)
    loss = PoseLoss(PoseLoss.Config(weights={"div": 0.0}))
    terms = loss(pred, target)
    expected = sum(loss.weights[k] * terms[k] for k in DEFAULT_WEIGHTS["paper"])
    torch.testing.assert_close(terms["total"], expected)
    assert loss.weights["div"] == 0.0 and loss.weights["rec"] == 15.0
    with pytest.raises(RecipeError, match="unknown terms"):
        PoseLoss(PoseLoss.Config(weights={"delta": 1.0}))
    with pytest.raises(ValueError, match=r"target\.mask"):
        PoseLoss()(pred, target._replace(model=None))
    with pytest.raises(FloatingPointError, match="ocd"):
        check_finite({"ocd": torch.tensor(float("nan")), "div": torch.tensor(1.0)})


class _TinyNet(nn.Module):
    """Detector -> GAFA -> reconstructor / NOCS / pose heads, with a linear point embedding."""

    def __init__(self) -> None:
        super().__init__()
        c = 16
        self.embed = nn.Linear(3, c)
        self.detector = KeypointDetector(
            KeypointDetector.Config(num_keypoints=8, dim=c, num_blocks=1, num_heads=2, dim_ffn=c)
        )
        self.gafa = GeometricAwareFeatureAggregator(
            GeometricAwareFeatureAggregator.Config(dim=c, neighbours=(4,))
        )
        self.recon = Reconstructor(Reconstructor.Config(dim=c, hidden=16, points_per_keypoint=4))
        self.nocs = NOCSPredictor(
            NOCSPredictor.Config(
                dim=c, hidden=16, num_blocks=1, num_heads=2, dim_ffn=c, num_categories=2, bins=16
            )
        )
        self.pose = PoseSizeEstimator(PoseSizeEstimator.Config(dim=c, hidden=32, bottleneck=16))

    def forward(self, points: torch.Tensor, category: torch.Tensor) -> PosePrediction:
        centre = points.mean(1, keepdim=True)
        pts = points - centre
        feats = self.embed(pts * 10)
        det = self.detector(pts, feats)
        f = self.gafa(det.features, det.xyz, feats, pts)
        recon, delta = self.recon(det.xyz, f)
        nocs = self.nocs(f, category)
        rot, trans, size = self.pose(det.xyz, nocs, f)
        return PosePrediction(
            det.xyz + centre, nocs, recon + centre, rot, trans + centre[:, 0], size, delta
        )


@pytest.fixture
def single_thread():
    """One intra-op thread for this test only: tiny ops on a loaded 2-core box otherwise spend
    seconds in OpenMP barriers (measured: 10 ms vs ~2 s per step). Restored afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.mark.parametrize("variant", ["paper", "agpose"])
def test_tiny_network_fits_a_fixed_batch(variant: str, single_thread: None) -> None:
    torch.manual_seed(0)
    target, _ = _synthetic_batch(batch=2, n=64, outliers=8, seed=12)
    net, loss = _TinyNet(), PoseLoss(PoseLoss.Config(variant=variant))
    category = torch.tensor([0, 1])
    opt = torch.optim.Adam(net.parameters(), lr=2e-3)
    history = []
    for _ in range(40):
        terms = loss(net(target.points, category), target)
        check_finite(terms)
        opt.zero_grad()
        terms["total"].backward()
        opt.step()
        history.append(terms["total"].item())
    assert min(history[-5:]) < 0.5 * history[0], history
