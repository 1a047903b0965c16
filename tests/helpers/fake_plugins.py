"""Tiny components registered through explicit entry points in registry and recipe tests."""

from __future__ import annotations

import dataclasses
from typing import Literal

import torch
from torch import Tensor, nn

from gce.models.interfaces import Fusion, PointEncoder, Prior, PriorOutput


class FakeFusion(Fusion):
    """Adds a learned bias to keypoint features (test double)."""

    prototype_tokens = "key"
    plugin_api = ">=1,<2"

    @dataclasses.dataclass
    class Config:
        """Parameters of the fake fusion."""

        feature_dim: int = 8
        heads: int = 2
        mode: Literal["add", "mul"] = "add"
        dropout: float = 0.0
        widths: tuple[int, ...] = (4, 4)

    def __init__(self, config: Config) -> None:
        super().__init__(config)
        self.feature_dim = config.feature_dim
        self.bias = nn.Parameter(torch.zeros(config.feature_dim))

    def forward(
        self,
        keypoint_xyz: Tensor,
        keypoint_features: Tensor,
        global_xyz: Tensor | None,
        global_features: Tensor | None,
    ) -> Tensor:
        """Return the features plus the bias."""
        return keypoint_features + self.bias


class FakePointEncoder(PointEncoder):
    """A per-point linear map (test double)."""

    plugin_api = ">=1,<2"

    @dataclasses.dataclass
    class Config:
        """Parameters of the fake encoder."""

        out_dim: int = 4

    def __init__(self, config: Config) -> None:
        super().__init__(config)
        self.out_dim = config.out_dim
        self.linear = nn.Linear(3, config.out_dim)

    def forward(self, xyz: Tensor, features: Tensor | None = None) -> Tensor:
        """Project xyz."""
        return self.linear(xyz)


class NoConfig:
    """Not a component: no Config dataclass."""


class FakePrior(Prior):
    """Returns the observed points as the prior (test double)."""

    points = "instance"
    plugin_api = ">=1,<2"

    @dataclasses.dataclass
    class Config:
        """Parameters of the fake prior."""

        scale: float = 1.0

    def forward(self, observed_xyz: Tensor, category: Tensor) -> PriorOutput:
        """Scale the observation."""
        return PriorOutput(observed_xyz * self.config.scale, None)
