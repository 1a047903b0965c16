"""run_component: a plugin's broken forward is the plugin's error, with the expected shape."""

from __future__ import annotations

import pytest
import torch

from gce.errors import PluginError
from gce.models.interfaces import run_component
from gce.registry import PluginInfo
from helpers.fake_plugins import FakePointEncoder


def _encoder(distribution: str) -> FakePointEncoder:
    encoder = FakePointEncoder(FakePointEncoder.Config(out_dim=4))
    encoder.gce_plugin_info = PluginInfo(
        "fake_points", "gce.encoders", distribution, "1.2", "helpers.fake_plugins:X"
    )
    return encoder


def test_right_shapes_pass_through() -> None:
    xyz = torch.zeros(2, 5, 3)
    out = run_component(_encoder("pkg"), "point encoder", {"output": (2, 5, 4)}, xyz, None)
    assert out.shape == (2, 5, 4)


def test_wrong_shape_names_the_plugin_and_the_expected_shape() -> None:
    xyz = torch.zeros(2, 5, 3)
    with pytest.raises(PluginError) as excinfo:
        run_component(_encoder("pkg"), "point encoder", {"output": (2, 5, None, 6)}, xyz, None)
    message = str(excinfo.value)
    assert "point encoder 'fake_points' from distribution 'pkg' 1.2" in message
    assert "shape (2, 5, 4)" in message and "expects (2, 5, '*', 6)" in message


def test_a_plugin_forward_that_raises_is_the_plugin_error() -> None:
    with pytest.raises(PluginError, match=r"failed in forward on inputs of shapes \(\(2, 5, 7\)"):
        run_component(_encoder("pkg"), "point encoder", {}, torch.zeros(2, 5, 7), None)


def test_a_builtin_fault_is_an_internal_error() -> None:
    with pytest.raises(RuntimeError, match="built-in point encoder"):
        run_component(
            _encoder("gce"), "point encoder", {"output": (2, 5, 6)}, torch.zeros(2, 5, 3), None
        )
    with pytest.raises(RuntimeError):  # the original exception, unchanged
        run_component(_encoder("gce"), "point encoder", {}, torch.zeros(2, 5, 7), None)
