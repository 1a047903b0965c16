"""gce's CPU SyncBatchNorm plugin: swaps BatchNorm layers in and out, sharing their state.

Its synchronised statistics are checked end to end by test_pose_ddp.py (two gloo processes
against one); here the single-process behaviour and the layer swap.
"""

from __future__ import annotations

import torch
from torch import nn

from gce.tasks.layer_sync import CPUSyncBatchNorm, GlooSyncBatchNorm, layer_sync_for


def _model() -> nn.Module:
    torch.manual_seed(0)
    return nn.Sequential(
        nn.Conv2d(3, 4, 1), nn.BatchNorm2d(4), nn.Sequential(nn.Flatten(2), nn.BatchNorm1d(4))
    )


def test_apply_and_revert_swap_every_batchnorm_and_keep_its_state() -> None:
    model = _model()
    weight = model[1].weight
    synced = CPUSyncBatchNorm().apply(model)
    layers = [m for m in synced.modules() if isinstance(m, GlooSyncBatchNorm)]
    assert len(layers) == 2 and layers[0].weight is weight
    assert [layer.original for layer in layers] == [nn.BatchNorm2d, nn.BatchNorm1d]
    reverted = CPUSyncBatchNorm().revert(synced)
    assert isinstance(reverted[1], nn.BatchNorm2d) and isinstance(reverted[2][1], nn.BatchNorm1d)
    assert reverted[1].weight is weight
    assert not any(isinstance(m, GlooSyncBatchNorm) for m in reverted.modules())


def test_without_a_process_group_it_is_plain_batchnorm() -> None:
    reference, model = _model(), CPUSyncBatchNorm().apply(_model())
    x = torch.randn(5, 3, 2, 3)
    torch.testing.assert_close(model(x), reference(x))
    torch.testing.assert_close(model[1].running_var, reference[1].running_var)
    model.eval()
    reference.eval()
    torch.testing.assert_close(model(x), reference(x))


def test_the_plugin_is_chosen_for_cpu_only() -> None:
    assert isinstance(layer_sync_for("cpu"), CPUSyncBatchNorm)
    assert layer_sync_for("gpu") is None
