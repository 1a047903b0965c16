"""Invariants of the deep linear shape model (paper §3.2, eq. 4)."""

import pytest
import torch

from gce.models.shape_model import (
    DeepLinearShapeModel,
    InstanceCodes,
    fold_mean_code,
    fold_mean_scale,
    normalise_basis,
    raw_from_scale,
    scale_from_raw,
)

K, NP, D = 2, 16, 3


def _model(basis="pointwise", seed=0):
    torch.manual_seed(seed)
    model = DeepLinearShapeModel(K, NP, D, basis=basis)
    with torch.no_grad():
        model.prototypes.copy_(torch.randn(K, NP, 3))
        if model.basis_vectors is not None:
            model.basis_vectors.copy_(torch.randn(K, D, NP, 3))
    return model


def test_zero_codes_unit_scale_give_the_prototype():
    model = _model()
    model.activate_all()
    category = torch.tensor([0, 1, 1])
    out = model(category, torch.zeros(3, D), torch.ones(3, 3))
    assert torch.equal(out, model.prototypes[category])
    scale = torch.tensor([[2.0, 0.5, 1.0]]).expand(3, 3)
    assert torch.allclose(
        model(category, torch.zeros(3, D), scale), model.prototypes[category] * scale[:, None]
    )


def test_forward_is_the_linear_model_and_scales_elementwise():
    model = _model()
    model.activate_all()
    category = torch.tensor([1, 0])
    a = torch.randn(2, D)
    s = torch.rand(2, 3) + 0.5
    expected = s[:, None] * (
        model.prototypes[category] + (a[:, :, None, None] * model.basis_vectors[category]).sum(1)
    )
    assert torch.allclose(model(category, a, s), expected, atol=1e-6)
    # linear in the codes (s = 1): deformations add up
    b = torch.randn(2, D)
    base = model.prototypes[category]
    lhs = model(category, a + b) - base
    assert torch.allclose(lhs, (model(category, a) - base) + (model(category, b) - base), atol=1e-5)


def test_point_order_equivariance_and_features_follow_indices():
    model = _model()
    model.activate_all()
    model.set_features(torch.arange(K * NP, dtype=torch.float32).reshape(K, NP, 1))
    perm = torch.randperm(NP)
    permuted = DeepLinearShapeModel(K, NP, D)
    with torch.no_grad():
        permuted.prototypes.copy_(model.prototypes[:, perm])
        permuted.basis_vectors.copy_(model.basis_vectors[:, :, perm])
    permuted.activate_all()
    permuted.set_features(model.features[:, perm])
    category, a, s = torch.tensor([0, 1]), torch.randn(2, D), torch.rand(2, 3) + 0.5
    assert torch.allclose(permuted(category, a, s), model(category, a, s)[:, perm], atol=1e-6)
    assert torch.equal(permuted.point_features(category), model.point_features(category)[:, perm])


def test_activation_leaves_the_output_unchanged():
    # point-wise basis starts at exactly zero
    model = DeepLinearShapeModel(K, NP, D)
    with torch.no_grad():
        model.prototypes.copy_(torch.randn(K, NP, 3))
    category, a = torch.tensor([0, 1]), torch.randn(2, D)
    before = model(category, a, torch.ones(2, 3))
    model.activate_all()
    assert torch.equal(model(category, a, torch.ones(2, 3)), before)
    # parametric fields start near zero (last layer N(0, 0.01^2))
    param = DeepLinearShapeModel(K, NP, D, basis="parametric")
    with torch.no_grad():
        param.prototypes.copy_(torch.randn(K, NP, 3) * 0.3)
    before = param(category, a)
    param.activate_all()
    assert (param(category, a) - before).abs().max() < 0.2
    assert param.basis().shape == (K, D, NP, 3)


@pytest.mark.parametrize("basis", ["pointwise", "parametric"])
def test_inactive_scale_and_basis_get_no_gradient(basis):
    model = _model(basis)
    model.set_phase(0, scale=False, num_active_basis=1)
    model.set_phase(1, scale=True, num_active_basis=2)
    codes = InstanceCodes(4, D, seed=1)
    index, category = torch.arange(4), torch.tensor([0, 0, 1, 1])
    a, raw = codes(index)
    out = model(category, a, model.scale(raw))
    out.pow(2).sum().backward()
    assert torch.all(codes.codes.grad[:2, 1:] == 0) and torch.all(codes.codes.grad[:2, 0] != 0)
    assert torch.all(codes.codes.grad[2:, 2:] == 0) and torch.all(codes.codes.grad[2:, :2] != 0)
    assert torch.all(codes.raw_scale.grad[:2] == 0) and torch.all(codes.raw_scale.grad[2:] != 0)
    if basis == "pointwise":
        grad = model.basis_vectors.grad
        assert torch.all(grad[0, 1:] == 0) and grad[0, 0].abs().sum() > 0
        assert torch.all(grad[1, 2:] == 0) and grad[1, :2].abs().sum() > 0
    else:
        last = model.fields.weights[-1].grad
        assert torch.all(last[0, 1:] == 0) and torch.all(last[1, 2:] == 0)
        assert last[0, 0].abs().sum() > 0
    assert model.prototypes.grad.abs().sum() > 0


def test_reparametrisations_leave_reconstructions_unchanged():
    model = _model()
    model.activate_all()
    codes = torch.randn(5, D) * 3
    basis, prototype = model.basis_vectors[0].detach(), model.prototypes[0].detach()

    def recon(c, v, a):
        return c + torch.einsum("jd,dic->jic", a, v)

    reference = recon(prototype, basis, codes)
    v2, a2 = normalise_basis(basis * 7.0, codes / 7.0)
    assert torch.allclose(recon(prototype, v2, a2), reference, atol=1e-5)
    rms = v2.pow(2).sum(-1).mean(-1).sqrt()
    assert torch.allclose(rms, torch.ones(D))
    c3, a3 = fold_mean_code(prototype, basis, codes)
    assert torch.allclose(recon(c3, basis, a3), reference, atol=1e-5)
    assert torch.allclose(a3.mean(0), torch.zeros(D), atol=1e-6)
    scale = torch.rand(5, 3) + 0.5
    c4, v4, s4 = fold_mean_scale(prototype, basis, scale)
    assert torch.allclose(s4[:, None] * recon(c4, v4, codes), scale[:, None] * reference, atol=1e-5)
    assert torch.allclose(s4.log().mean(0), torch.zeros(3), atol=1e-6)


@pytest.mark.parametrize("parametrisation", ["exp", "softplus"])
def test_scale_parametrisation_positive_and_invertible(parametrisation):
    raw = torch.linspace(-5, 5, 11)
    scale = scale_from_raw(raw, parametrisation)
    assert torch.all(scale > 0)
    assert scale_from_raw(torch.zeros(1), parametrisation).item() == pytest.approx(1.0)
    assert torch.allclose(raw_from_scale(scale, parametrisation), raw, atol=1e-4)


def test_gradient_repeats_at_two_threads_with_repeated_categories():
    """A batch with many views of few categories gives the same gradient every time.

    Advanced indexing's CPU backward summed a category's repeated rows in a thread-dependent
    order, so two runs of the same stage drifted apart at two threads.
    """
    num_categories, num_points, num_basis, batch = 10, 2048, 8, 40
    torch.manual_seed(0)
    model = DeepLinearShapeModel(num_categories, num_points, num_basis)
    with torch.no_grad():
        model.prototypes.copy_(torch.randn(num_categories, num_points, 3))
        assert model.basis_vectors is not None
        model.basis_vectors.copy_(torch.randn(num_categories, num_basis, num_points, 3))
    for category in range(num_categories):
        model.set_phase(category, scale=True, num_active_basis=num_basis)
    category = torch.randint(0, num_categories, (batch,))
    codes, scale = torch.randn(batch, num_basis), torch.rand(batch, 3) + 0.5
    upstream = torch.randn(batch, num_points, 3)

    def gradients() -> list[torch.Tensor]:
        model.zero_grad()
        model(category, codes, scale).backward(upstream)
        return [p.grad.clone() for p in (model.prototypes, model.basis_vectors)]

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        first = gradients()
        for _ in range(20):
            assert all(torch.equal(a, b) for a, b in zip(gradients(), first, strict=True))
    finally:
        torch.set_num_threads(before)
