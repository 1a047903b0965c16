"""Torch-free configs and :class:`~gce.registry.PluginSpec` declarations of gce's built-ins.

gce's own entry points (``pyproject.toml``) name the specs here, so validating a recipe and
``gce plugins`` never import a network or a DataModule (docs/architecture.md, "Component
configs"). Each spec names its implementation (``module:Class``), imported only to build it.
"""
