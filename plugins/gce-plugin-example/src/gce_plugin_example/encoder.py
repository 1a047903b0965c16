"""``pointmlp_lite``: a PointNet-style per-point encoder (shared MLP + global max-pool).

Each point's feature is its local MLP embedding concatenated with the cloud's max-pooled
embedding, projected to ``out_dim``; a cheap stand-in for PointNet++ when prototyping.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from gce.models.interfaces import PointEncoder
from gce_plugin_example.configs import PLUGIN_API, PointMLPLiteConfig


class PointMLPLite(PointEncoder):
    """Shared per-point MLP with a max-pooled global feature (example plugin)."""

    Config = PointMLPLiteConfig
    plugin_api = PLUGIN_API

    def __init__(self, config: PointMLPLiteConfig) -> None:
        super().__init__(config)
        self.in_features = config.in_features
        self.out_dim = 128 if config.out_dim is None else config.out_dim
        self.local = nn.Sequential(
            nn.Linear(3 + config.in_features, config.hidden_dim),
            nn.LayerNorm(config.hidden_dim),
            nn.ReLU(),
            nn.Linear(config.hidden_dim, config.hidden_dim),
        )
        self.head = nn.Linear(2 * config.hidden_dim, self.out_dim)

    def forward(self, xyz: Tensor, features: Tensor | None = None) -> Tensor:
        """Map ``(B, N, 3)`` points (and optional features) to ``(B, N, out_dim)``."""
        inputs = xyz if features is None else torch.cat([xyz, features], dim=-1)
        local = self.local(inputs)
        pooled = local.max(dim=1, keepdim=True).values.expand_as(local)
        return self.head(torch.cat([local, pooled], dim=-1))
