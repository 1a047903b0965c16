import math

import numpy as np
import pytest
import torch

from gce.geometry.rotations import (
    axis_angle_to_matrix,
    canonicalize_symmetric_y,
    euler_xyz_to_matrix,
    matrix_to_axis_angle,
    matrix_to_rotation_6d,
    random_rotations,
    rotation_6d_to_matrix,
    rotation_about_y,
)


def _is_rotation(r: torch.Tensor, atol: float = 1e-5) -> bool:
    eye = torch.eye(3, dtype=r.dtype).expand_as(r)
    return torch.allclose(r @ r.transpose(-1, -2), eye, atol=atol) and torch.allclose(
        torch.linalg.det(r), torch.ones(r.shape[:-2], dtype=r.dtype), atol=atol
    )


def test_random_rotations_are_rotations_and_seeded():
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    r = random_rotations(64, generator=g1)
    assert _is_rotation(r)
    assert torch.equal(r, random_rotations(64, generator=g2))


def test_6d_round_trip_and_gram_schmidt():
    r = random_rotations(16, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(rotation_6d_to_matrix(matrix_to_rotation_6d(r)), r, atol=1e-5)
    noisy = matrix_to_rotation_6d(r) * 3.0 + 0.01 * torch.randn(16, 6)
    assert _is_rotation(rotation_6d_to_matrix(noisy))


def test_axis_angle_round_trip():
    r = random_rotations(16, generator=torch.Generator().manual_seed(1))
    assert torch.allclose(axis_angle_to_matrix(matrix_to_axis_angle(r)), r, atol=1e-4)
    quarter = axis_angle_to_matrix(torch.tensor([[0.0, 0.0, math.pi / 2]]))[0]
    assert torch.allclose(
        quarter @ torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 1.0, 0.0]), atol=1e-6
    )


def test_euler_is_rx_ry_rz():
    a = torch.tensor([0.3, -0.2, 0.5])
    rx = axis_angle_to_matrix(torch.tensor([a[0], 0, 0]))
    ry = axis_angle_to_matrix(torch.tensor([0, a[1], 0]))
    rz = axis_angle_to_matrix(torch.tensor([0, 0, a[2]]))
    assert torch.allclose(euler_xyz_to_matrix(a), rx @ ry @ rz, atol=1e-6)


@pytest.mark.parametrize("seed", range(5))
def test_canonical_rotation_is_max_trace_member_of_y_orbit(seed):
    r = random_rotations(1, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)[0]
    canon = canonicalize_symmetric_y(r)
    delta = r.T @ canon  # must be a rotation about y
    assert torch.allclose(delta[1], torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), atol=1e-9)
    thetas = torch.linspace(-math.pi, math.pi, 3601, dtype=torch.float64)
    traces = torch.diagonal(r @ rotation_about_y(thetas), dim1=-2, dim2=-1).sum(-1)
    assert torch.trace(canon) >= traces.max() - 1e-6
    # idempotent, and numpy agrees with torch (the sample builder uses numpy)
    assert torch.allclose(canonicalize_symmetric_y(canon), canon, atol=1e-9)
    np.testing.assert_allclose(canonicalize_symmetric_y(r.numpy()), canon.numpy(), atol=1e-9)


def test_canonical_rotation_is_orbit_invariant():
    r = random_rotations(1, generator=torch.Generator().manual_seed(9), dtype=torch.float64)[0]
    spun = r @ rotation_about_y(torch.tensor(1.1, dtype=torch.float64))
    assert torch.allclose(canonicalize_symmetric_y(spun), canonicalize_symmetric_y(r), atol=1e-9)
