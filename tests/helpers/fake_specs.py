"""Torch-free plugin declarations for the registry tests (this module imports no torch)."""

from __future__ import annotations

import dataclasses

from gce.registry import PluginSpec, Width


@dataclasses.dataclass
class LightConfig:
    """Parameters of a declared fusion whose implementation cannot be imported."""

    feature_dim: int | None = None
    context: int = 4


LIGHT = PluginSpec(
    LightConfig,
    "helpers.broken_plugin:Missing",
    "fusion",
    plugin_api=">=1,<2",
    widths={"global_feature_dim": Width(("context",))},
    traits={"prototype_tokens": "value"},
    description="A declared fusion (test double).",
)

FUTURE = dataclasses.replace(LIGHT, plugin_api=">=2,<3")
"""The same declaration, built for a plugin API gce does not provide."""

UNDECLARED = dataclasses.replace(LIGHT, plugin_api=None)
"""The same declaration without a plugin-API range."""

MISMATCHED = PluginSpec(LightConfig, "helpers.fake_plugins:FakeFusion", "fusion", plugin_api=">=1")
"""A declaration whose implementation's Config is another class."""
