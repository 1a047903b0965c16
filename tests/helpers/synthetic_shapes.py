"""Seeded synthetic stage-1 artifacts and tiny regressors for the stage-2 / shape-bank tests."""

from __future__ import annotations

import torch

from gce.models.encoders.pointnet2 import PointNet2MSG
from gce.models.shape_regressor import ShapeRegressor
from gce.registry import component_node
from gce.ssr.stage1_artifact import InstanceCode, Stage1Artifact

TINY_ENCODER = component_node("pointnet2_msg", PointNet2MSG.Config.tiny())
"""The tiny PointNet++ preset as a recipe node."""


def synthetic_stage1(
    categories: int = 3, points: int = 32, basis: int = 2, per_category: int = 2, seed: int = 0
) -> Stage1Artifact:
    """Ellipsoid prototypes, random unit-RMS bases, ``per_category`` instances per class.

    The last category gets no instance (no model), like a class absent from training.
    """
    generator = torch.Generator().manual_seed(seed)
    directions = torch.nn.functional.normalize(
        torch.randn(categories, points, 3, generator=generator), dim=-1
    )
    radii = 0.2 + 0.2 * torch.rand(categories, 1, 3, generator=generator)
    vectors = torch.randn(categories, basis, points, 3, generator=generator)
    vectors = vectors / vectors.norm(dim=-1).pow(2).mean(-1).sqrt()[..., None, None]
    instances = []
    for k in range(categories - 1):
        for j in range(per_category):
            codes = (0.02 * torch.randn(basis, generator=generator)).tolist()
            scale = (1.0 + 0.1 * torch.randn(3, generator=generator)).tolist()
            instances.append(InstanceCode(f"c{k}-m{j}", k, codes, scale, 0.001))
    return Stage1Artifact(
        category_names=[f"cat{k}" for k in range(categories)],
        prototypes=directions * radii,
        basis=0.01 * vectors,
        instances=instances,
    )


def tiny_regressor(artifact: Stage1Artifact, shared: bool = False) -> ShapeRegressor:
    """A tiny-preset regressor matching ``artifact``."""
    return ShapeRegressor(
        lambda: PointNet2MSG(PointNet2MSG.Config.tiny()),
        len(artifact.category_names),
        artifact.num_basis,
        (16,),
        artifact.scale_parametrisation,
        shared,
    )


def partial_clouds(batch: int, points: int = 96, seed: int = 1) -> torch.Tensor:
    """Centred random half-spheres of about 10 cm, ``(batch, points, 3)``."""
    generator = torch.Generator().manual_seed(seed)
    xyz = torch.nn.functional.normalize(torch.randn(batch, points, 3, generator=generator), dim=-1)
    xyz = 0.1 * torch.where(xyz[..., 2:] > 0, xyz, -xyz)
    return xyz - xyz.mean(dim=1, keepdim=True)
