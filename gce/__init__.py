"""gce: GCE-Pose (CVPR 2025) category-level object pose and size estimation, as a Lightning app.

The package is organised as the architecture in the README describes: ``recipe`` and
``registry`` (configuration and plugins), ``geometry`` (point operations, rotations, boxes),
``data`` (readers, SynthCat, DataModules), ``models`` (plain ``nn.Module`` networks),
``tasks`` (LightningModules), ``metrics`` (the NOCS / HouseCat6D protocol).
"""

from __future__ import annotations

__version__ = "0.1.0"

__all__ = ["__version__", "load_model"]


def __getattr__(name: str) -> object:  # PEP 562 lazy attribute
    """``gce.load_model`` without importing torch at ``import gce`` time."""
    if name == "load_model":
        from gce.delivery.predict import load_model

        return load_model
    raise AttributeError(f"module 'gce' has no attribute {name!r}")
