"""Kabsch rotation between corresponding point sets."""

from __future__ import annotations

import pytest
import torch

from gce.geometry.alignment import kabsch_rotation
from gce.geometry.rotations import random_rotations


def test_recovers_the_rotation_of_a_rigid_motion() -> None:
    g = torch.Generator().manual_seed(0)
    rotation = random_rotations(4, generator=g)
    source = torch.randn(4, 10, 3, generator=g)
    target = 0.3 * source @ rotation.transpose(1, 2) + torch.randn(4, 1, 3, generator=g)
    torch.testing.assert_close(kabsch_rotation(source, target), rotation, atol=1e-5, rtol=0)


def test_planar_and_reflected_sets_still_give_proper_rotations() -> None:
    g = torch.Generator().manual_seed(1)
    rotation = random_rotations(3, generator=g)
    flat = torch.randn(3, 8, 3, generator=g)
    flat[..., 2] = 0.0
    torch.testing.assert_close(
        kabsch_rotation(flat, flat @ rotation.transpose(1, 2)), rotation, atol=1e-5, rtol=0
    )
    mirrored = kabsch_rotation(flat, -flat @ rotation.transpose(1, 2))
    torch.testing.assert_close(torch.linalg.det(mirrored), torch.ones(3), atol=1e-5, rtol=0)


def test_weights_ignore_outliers_and_degenerate_sets_stay_finite() -> None:
    g = torch.Generator().manual_seed(2)
    rotation = random_rotations(1, generator=g)
    source = torch.randn(1, 12, 3, generator=g)
    target = source @ rotation.transpose(1, 2)
    target[:, :3] = torch.randn(1, 3, 3, generator=g) * 5
    weights = torch.ones(1, 12)
    weights[:, :3] = 0.0
    torch.testing.assert_close(
        kabsch_rotation(source, target, weights), rotation, atol=1e-5, rtol=0
    )
    assert torch.isfinite(kabsch_rotation(torch.zeros(2, 5, 3), torch.zeros(2, 5, 3))).all()
    with pytest.raises(ValueError, match=r"\(B, M, 3\)"):
        kabsch_rotation(torch.zeros(5, 3), torch.zeros(5, 3))
