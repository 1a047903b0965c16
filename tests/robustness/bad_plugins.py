"""A third-party plugin whose constructor fails, as one built for another environment would."""

from __future__ import annotations

import dataclasses

from torch import Tensor

from gce.models.interfaces import Fusion


class FlakyFusion(Fusion):
    """Validates like any fusion, then raises in ``__init__``."""

    consumes_prior = False
    plugin_api = ">=1,<2"

    @dataclasses.dataclass
    class Config:
        """Parameters of the flaky fusion."""

        feature_dim: int = 32

    def __init__(self, config: Config) -> None:
        raise RuntimeError("libflaky_ops.so was built for torch 2.1; this is another torch")

    def forward(
        self,
        keypoint_xyz: Tensor,
        keypoint_features: Tensor,
        global_xyz: Tensor | None,
        global_features: Tensor | None,
    ) -> Tensor:
        """Never reached."""
        raise NotImplementedError
