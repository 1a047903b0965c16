"""The core blocks reproduce AG-Pose's state-dict layout (docs/agpose-checkpoint-format.json)."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from gce.models.agpose_keys import AGPOSE_CORE_PREFIXES, rename_core_keys
from gce.models.gafa import GeometricAwareFeatureAggregator
from gce.models.heads import NOCSPredictor, PoseSizeEstimator, Reconstructor
from gce.models.keypoints import KeypointDetector

# (tensors in the state dict, trainable parameters) per AG-Pose prefix, HouseCat6D config.
EXPECTED = {
    "IAKD.": (73, 2_662_400),
    "GAFA.": (98, 1_945_088),
    "nocs_predictor.": (51, 2_698_880),
    "estimator.": (34, 2_043_276),
    "reconstructor.": (16, 713_886),
}
SHAPES = {
    "IAKD.kpt_query": (96, 256),
    "IAKD.attn_layer.attn_blocks.3.multihead_attn.in_proj_weight": (768, 256),
    "IAKD.attn_layer.attn_blocks.0.ffn.3.weight": (256, 256),
    "GAFA.GAFA_blocks.1.fuse_mlp.4.running_var": (256,),
    "GAFA.GAFA_blocks.0.fc_delta_1.0.weight": (256, 512),
    "GAFA.GAFA_blocks.1.fc_in.0.weight": (256, 256, 1),
    "nocs_predictor.atten_mlp.4.weight": (1920, 512, 1),
    "nocs_predictor.self_attn_layer.attn_blocks.1.self_attn.in_proj_bias": (768,),
    "estimator.pose_mlp2.2.weight": (512, 512, 1),
    "estimator.rotation_estimator.4.weight": (6, 256),
    "reconstructor.shape_decoder.4.weight": (30, 512, 1),
}


def _core() -> dict[str, nn.Module]:
    return {
        "IAKD.": KeypointDetector(),
        "GAFA.": GeometricAwareFeatureAggregator(),
        "nocs_predictor.": NOCSPredictor(),
        "estimator.": PoseSizeEstimator(),
        "reconstructor.": Reconstructor(),
    }


def test_paper_configuration_matches_agpose_layout_and_counts() -> None:
    core = _core()
    assert tuple(core) == AGPOSE_CORE_PREFIXES
    state = {p + k: v for p, m in core.items() for k, v in m.state_dict().items()}
    for prefix, (tensors, params) in EXPECTED.items():
        assert sum(k.startswith(prefix) for k in state) == tensors, prefix
        assert sum(p.numel() for p in core[prefix].parameters() if p.requires_grad) == params
    for key, shape in SHAPES.items():
        assert tuple(state[key].shape) == shape, key
    assert "nocs_predictor.bins_center" not in state  # recomputed, as in AG-Pose


def test_nocs_categories_set_the_last_layer() -> None:
    head = NOCSPredictor(NOCSPredictor.Config(num_categories=6))
    assert head.atten_mlp[4].weight.shape == (1152, 512, 1)
    assert sum(p.numel() for p in head.parameters()) == 2_304_896


def test_rename_core_keys_round_trips_into_the_modules() -> None:
    core = _core()
    agpose = {p + k: v.clone() for p, m in core.items() for k, v in m.state_dict().items()}
    agpose["feature_mlp.0.weight"] = torch.zeros(128, 384, 1)
    target = nn.ModuleDict({name.rstrip("."): m for name, m in _core().items()})
    prefixes = {p: f"{p.rstrip('.')}." for p in AGPOSE_CORE_PREFIXES}
    renamed = rename_core_keys(agpose, prefixes)
    assert "feature_mlp.0.weight" not in renamed
    target.load_state_dict(renamed, strict=True)
    torch.testing.assert_close(target["IAKD"].kpt_query, core["IAKD."].kpt_query)
    with pytest.raises(KeyError, match="GAFA"):
        rename_core_keys(agpose, {"IAKD.": "x."})
