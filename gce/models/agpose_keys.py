"""How AG-Pose checkpoint keys map onto gce's keypoint core and heads.

Reference: ``docs/agpose-checkpoint-format.json`` (the official state-dict layout).

The five blocks below mirror AG-Pose's module trees exactly: inside each block every parameter
and buffer has AG-Pose's relative name, shape and layout (``Conv1d`` weights ``(out, in, 1)``,
the attention ``in_proj_weight`` packing ``[W_q; W_k; W_v]``, BatchNorm running statistics and
``num_batches_tracked``). Importing is therefore a pure prefix rename, no reshaping:

============================  =====================================================  ==========
AG-Pose prefix                gce module                                             tensors
============================  =====================================================  ==========
``IAKD.``                     :class:`gce.models.keypoints.KeypointDetector`           73
``GAFA.``                     :class:`gce.models.gafa.GeometricAwareFeatureAggregator` 98
``nocs_predictor.``           :class:`gce.models.heads.NOCSPredictor`                  51
``estimator.``                :class:`gce.models.heads.PoseSizeEstimator`              34
``reconstructor.``            :class:`gce.models.heads.Reconstructor`                  16
============================  =====================================================  ==========

Notes for an importer:

- ``NOCSPredictor.bins_center`` is a non-persistent buffer, as AG-Pose's plain attribute: it is
  in neither state dict.
- ``nocs_predictor.atten_mlp.4`` has ``num_categories · 3 · 64`` rows (1920 HouseCat6D, 1152
  NOCS), rows ordered ``[category][axis][bin]``, which is the order
  :meth:`gce.models.heads.NOCSPredictor.bin_logits` reads them in; set
  ``NOCSPredictor.Config.num_categories`` from the checkpoint's shape.
- ``PoseSizeEstimator`` converts its 6D output with AG-Pose's y-first Gram-Schmidt
  (:func:`gce.models.heads.ortho6d_to_matrix`), so imported rotation heads mean the same thing.
- The other AG-Pose prefixes (``rgb_extractor.``, ``feature_mlp.``, ``pts_extractor.``) belong to
  the encoders and the observation-feature code, not to these blocks.
"""

from __future__ import annotations

from collections.abc import Mapping

from torch import Tensor

__all__ = ["AGPOSE_CORE_PREFIXES", "rename_core_keys"]

AGPOSE_CORE_PREFIXES: tuple[str, ...] = (
    "IAKD.",
    "GAFA.",
    "nocs_predictor.",
    "estimator.",
    "reconstructor.",
)
"""AG-Pose's top-level prefixes of the blocks in this package."""


def rename_core_keys(
    state_dict: Mapping[str, Tensor], prefixes: Mapping[str, str]
) -> dict[str, Tensor]:
    """Rename AG-Pose core keys to a gce network's attribute paths.

    Args:
        state_dict: An AG-Pose state dict (or any part of it).
        prefixes: AG-Pose prefix -> gce prefix for each of :data:`AGPOSE_CORE_PREFIXES`, e.g.
            ``{"IAKD.": "keypoint_detector.", ...}``; missing prefixes are a ``KeyError``.

    Returns:
        The tensors under the core prefixes, renamed; keys of other prefixes are left out
        (they belong to other importers).
    """
    missing = [p for p in AGPOSE_CORE_PREFIXES if p not in prefixes]
    if missing:
        raise KeyError(f"no gce prefix given for AG-Pose prefixes {missing}")
    out: dict[str, Tensor] = {}
    for key, value in state_dict.items():
        for source in AGPOSE_CORE_PREFIXES:
            if key.startswith(source):
                out[prefixes[source] + key[len(source) :]] = value
                break
    return out
