import pytest
import torch

from gce.geometry.chamfer import chamfer_distance, nearest_neighbor, one_sided_chamfer


def _brute(x, y):
    d = ((x[:, :, None] - y[:, None]) ** 2).sum(-1)
    return d.min(2).values.mean(1) + d.min(1).values.mean(1)


def test_hand_example_three_points():
    x = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 2, 0]])
    y = torch.tensor([[0.0, 0, 0], [1, 1, 0]])
    # x -> y: 0, 1 (to (1,1,0)), min(4, 1+1=2)=2  -> mean 1
    # y -> x: 0, min(2, 1, 1+1=2)=1              -> mean 0.5
    assert chamfer_distance(x, y).item() == pytest.approx(1.5)
    # one-sided, unsquared: x -> y distances 0, 1, sqrt(2)
    expected = (0 + 1 + 2**0.5) / 3
    assert one_sided_chamfer(x, y).item() == pytest.approx(expected, rel=1e-6)
    assert one_sided_chamfer(x, y, squared=True).item() == pytest.approx(1.0)


def test_symmetric_zero_and_order_invariant():
    g = torch.Generator().manual_seed(0)
    x, y = torch.randn(3, 50, 3, generator=g), torch.randn(3, 70, 3, generator=g)
    forward = chamfer_distance(x, y, reduction="none")
    assert torch.allclose(forward, chamfer_distance(y, x, reduction="none"))
    assert torch.allclose(forward, _brute(x, y), atol=1e-5)
    permuted = chamfer_distance(
        x[:, torch.randperm(50)], y[:, torch.randperm(70)], reduction="none"
    )
    assert torch.allclose(forward, permuted)
    assert torch.all(chamfer_distance(x, x.clone(), reduction="none") == 0)


def test_chunking_does_not_change_the_result():
    g = torch.Generator().manual_seed(1)
    x, y = torch.randn(2, 33, 3, generator=g), torch.randn(2, 17, 3, generator=g)
    full = chamfer_distance(x, y, reduction="none")
    tiny = chamfer_distance(x, y, reduction="none", max_elements=40)  # one source point per chunk
    assert torch.allclose(full, tiny)


def test_gradient_matches_brute_force():
    g = torch.Generator().manual_seed(2)
    x = torch.randn(2, 20, 3, generator=g, requires_grad=True)
    y = torch.randn(2, 25, 3, generator=g)
    chamfer_distance(x, y).backward()
    x_ref = x.detach().clone().requires_grad_(True)
    _brute(x_ref, y).mean().backward()
    assert torch.allclose(x.grad, x_ref.grad, atol=1e-6)


def test_masks_restrict_targets_and_mean():
    source = torch.tensor([[[0.0, 0, 0], [5.0, 0, 0]]])
    target = torch.tensor([[[1.0, 0, 0], [5.0, 0, 0]]])
    # without the second target point, both sources match (1,0,0): distances 1 and 4
    mask = torch.tensor([[True, False]])
    assert one_sided_chamfer(source, target, target_mask=mask).item() == pytest.approx(2.5)
    source_mask = torch.tensor([[True, False]])
    value = one_sided_chamfer(source, target, source_mask=source_mask)
    assert value.item() == pytest.approx(1.0)
    distance, index = nearest_neighbor(source[0], target[0])
    assert index.tolist() == [0, 1] and distance.tolist() == [1.0, 0.0]


def test_one_sided_gradient_finite_on_coincident_points():
    x = torch.zeros(1, 4, 3, requires_grad=True)
    one_sided_chamfer(x, torch.zeros(1, 4, 3)).backward()
    assert torch.isfinite(x.grad).all()
