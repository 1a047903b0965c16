"""``gated_pool``: keypoints take in a pooled global context through a learned gate.

A deliberately small alternative to GCE-Pose's cross-attention fusion (paper §3.4): the
global points' positions and features are embedded, max-pooled to one context vector, and
added to every keypoint feature through a per-channel sigmoid gate initialised near zero,
so the fusion starts as the identity F_out = F_kpt.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from gce.models.interfaces import Fusion
from gce_plugin_example.configs import PLUGIN_API, GatedPoolConfig


class GatedPoolFusion(Fusion):
    """Gated max-pooled global context added to keypoint features (example plugin)."""

    prototype_tokens = "key"

    Config = GatedPoolConfig
    plugin_api = PLUGIN_API

    def __init__(self, config: GatedPoolConfig) -> None:
        super().__init__(config)
        self.feature_dim = 256 if config.feature_dim is None else config.feature_dim
        self.global_feature_dim = config.global_feature_dim or 0
        self.embed = nn.Sequential(
            nn.Linear(3 + self.global_feature_dim, config.hidden_dim),
            nn.ReLU(),
            nn.Linear(config.hidden_dim, config.hidden_dim),
        )
        self.to_keypoints = nn.Linear(config.hidden_dim, self.feature_dim)
        self.gate = nn.Parameter(torch.full((self.feature_dim,), -4.0))

    def forward(
        self,
        keypoint_xyz: Tensor,
        keypoint_features: Tensor,
        global_xyz: Tensor | None,
        global_features: Tensor | None,
    ) -> Tensor:
        """Return ``F_kpt + sigmoid(gate) * W maxpool(embed([P_global, F_global]))``."""
        if global_xyz is None:
            return keypoint_features
        parts = [global_xyz] if global_features is None else [global_xyz, global_features]
        context = self.embed(torch.cat(parts, dim=-1)).max(dim=1).values
        update = torch.sigmoid(self.gate) * self.to_keypoints(context)
        return keypoint_features + update.unsqueeze(1)
