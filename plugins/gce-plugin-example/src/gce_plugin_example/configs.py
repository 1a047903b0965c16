"""Torch-free configs and declarations of the example plugin's components.

The entry points in ``pyproject.toml`` name the :class:`~gce.registry.PluginSpec` objects
below, so ``gce config`` and ``gce plugins`` read the plugin without importing torch or the
implementations (:mod:`gce_plugin_example.fusion`, :mod:`gce_plugin_example.encoder`).
"""

from __future__ import annotations

import dataclasses

from gce.registry import PluginSpec

PLUGIN_API = ">=1,<2"
"""The gce plugin API this plugin is written for: gce refuses it under any other."""


@dataclasses.dataclass
class GatedPoolConfig:
    """Parameters of :class:`gce_plugin_example.fusion.GatedPoolFusion`.

    Attributes:
        feature_dim: Keypoint feature width C. None: gce fills in the network's
            ``pose.network.feature_dim`` (256 when the fusion is built on its own).
        global_feature_dim: Width of the prior's semantic features (0: positions only).
            None: gce fills in the prior's ``semantic_dim`` (0 when built on its own).
        hidden_dim: Width of the context embedding.
    """

    feature_dim: int | None = None
    global_feature_dim: int | None = None
    hidden_dim: int = 128


@dataclasses.dataclass
class PointMLPLiteConfig:
    """Parameters of :class:`gce_plugin_example.encoder.PointMLPLite`.

    Attributes:
        in_features: Extra per-point input channels besides xyz.
        hidden_dim: Width of the shared MLP.
        out_dim: Width of the per-point output. None: gce fills in the width the network
            needs, ``pose.network.feature_dim - pose.network.image_feature_dim`` (128 when
            built on its own).
    """

    in_features: int = 0
    hidden_dim: int = 64
    out_dim: int | None = None


GATED_POOL = PluginSpec(
    GatedPoolConfig,
    "gce_plugin_example.fusion:GatedPoolFusion",
    "fusion",
    plugin_api=PLUGIN_API,
    traits={"prototype_tokens": "key", "consumes_prior": True},
    description="Gated max-pooled global context added to keypoint features (example plugin).",
)
"""``gated_pool``: widths ``feature_dim`` and ``global_feature_dim`` are its config fields."""

POINTMLP_LITE = PluginSpec(
    PointMLPLiteConfig,
    "gce_plugin_example.encoder:PointMLPLite",
    "point_encoder",
    plugin_api=PLUGIN_API,
    description="Shared per-point MLP with a max-pooled global feature (example plugin).",
)
"""``pointmlp_lite``: widths ``out_dim`` and ``in_features`` are its config fields."""
