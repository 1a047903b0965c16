"""``torch.compile`` of the dense blocks: one small module compiled for real, the wiring mocked."""

from __future__ import annotations

import pytest
import torch
from test_gce_pose import network

from gce.models.heads import Reconstructor


def test_a_compiled_dense_block_equals_the_eager_one(monkeypatch: pytest.MonkeyPatch) -> None:
    from torch._inductor import config as inductor_config

    monkeypatch.setattr(inductor_config, "compile_threads", 1)  # no worker pool to start
    torch.manual_seed(0)
    block = Reconstructor(Reconstructor.Config(dim=16, hidden=16, points_per_keypoint=2)).eval()
    args = (torch.randn(2, 6, 3), torch.randn(2, 6, 16))
    with torch.no_grad():
        eager = block(*args)
        block.compile(backend="inductor")
        compiled = block(*args)
    for a, b in zip(compiled, eager, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)
    assert not any("_orig_mod" in key for key in block.state_dict())  # names unchanged


def test_compile_dense_compiles_the_dense_blocks_only(monkeypatch: pytest.MonkeyPatch) -> None:
    compiled = []
    monkeypatch.setattr(
        torch.nn.Module, "compile", lambda self, **kw: compiled.append(type(self).__name__)
    )
    net = network("instance_semantic")
    net.compile_dense()
    assert sorted(compiled) == sorted(
        ["KeypointDetector", "GAFABlock", "Reconstructor", "NOCSPredictor", "PoseSizeEstimator"]
    )
