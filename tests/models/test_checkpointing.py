"""Activation checkpointing: same gradients and BatchNorm statistics, sampling not redone."""

from __future__ import annotations

import pytest
import torch
from test_gce_pose import inputs, network

from gce.models import gafa as gafa_module
from gce.models.encoders import pointnet2 as pointnet2_module
from gce.models.encoders.pointnet2 import _SetAbstractionMSG


def train_step(checkpointing: bool) -> torch.nn.Module:
    net = network("instance_semantic").train()
    net.set_activation_checkpointing(checkpointing)
    torch.manual_seed(3)
    out = net(**inputs())
    loss = out.rotation.sum() + out.translation.sum() + out.keypoint_nocs.square().sum()
    (loss + out.reconstruction.sum() + out.size.sum()).backward()
    return net


def test_gradients_and_batchnorm_statistics_equal_a_run_without() -> None:
    plain, checkpointed = train_step(False), train_step(True)
    grads = {n: p.grad for n, p in plain.named_parameters() if p.grad is not None}
    other = {n: p.grad for n, p in checkpointed.named_parameters() if p.grad is not None}
    assert grads.keys() == other.keys() and grads
    for name, grad in grads.items():
        torch.testing.assert_close(other[name], grad, atol=1e-6, rtol=1e-5, msg=name)
    buffers = dict(checkpointed.named_buffers())
    for name, buffer in plain.named_buffers():
        assert torch.equal(buffers[name], buffer), name  # updated once, not twice


def test_blocks_are_recomputed_but_sampling_is_not(monkeypatch: pytest.MonkeyPatch) -> None:
    calls = {"fps": 0, "knn": 0, "features": 0}

    def counting(name, function):
        def wrapped(*args, **kwargs):
            calls[name] += 1
            return function(*args, **kwargs)

        return wrapped

    monkeypatch.setattr(
        pointnet2_module,
        "farthest_point_sample_with_table",
        counting("fps", pointnet2_module.farthest_point_sample_with_table),
    )
    monkeypatch.setattr(gafa_module, "knn", counting("knn", gafa_module.knn))
    monkeypatch.setattr(
        _SetAbstractionMSG, "features", counting("features", _SetAbstractionMSG.features)
    )
    counts = {}
    for enabled in (False, True):
        calls.update(fps=0, knn=0, features=0)
        train_step(enabled)
        counts[enabled] = dict(calls)
    assert counts[True]["fps"] == counts[False]["fps"] > 0
    assert counts[True]["knn"] == counts[False]["knn"] > 0
    # the pose encoder's and the fusion geometry encoder's levels run again in backward
    assert counts[True]["features"] > counts[False]["features"]


def test_the_switch_is_a_network_option() -> None:
    net = network("instance_semantic")
    net.set_activation_checkpointing(True)
    assert net.point_encoder.activation_checkpointing and net.GAFA.activation_checkpointing
    assert net.fusion.geometry.activation_checkpointing
