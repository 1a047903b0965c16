"""The entry-point registry: lookup, provenance, errors, autoload switch."""

from __future__ import annotations

from importlib.metadata import EntryPoint

import pytest

from gce.errors import PluginError
from gce.registry import Registry, component_node
from helpers.fake_plugins import FakeFusion


def _entry(
    name: str, target: str, group: str = "gce.fusions", dist: str = "gce", version: str = "0.1.0"
) -> tuple[EntryPoint, str, str]:
    return EntryPoint(name, target, group), dist, version


def test_get_imports_the_named_class_only_and_reports_provenance() -> None:
    registry = Registry(
        entries=[
            _entry("fake", "helpers.fake_plugins:FakeFusion"),
            _entry("broken", "helpers.broken_plugin:X", dist="other"),
        ]
    )
    assert registry.get("gce.fusions", "fake") is FakeFusion  # broken one never imported
    info = registry.info("gce.fusions", "fake")
    assert (info.distribution, info.version, info.target) == (
        "gce",
        "0.1.0",
        "helpers.fake_plugins:FakeFusion",
    )
    assert registry.names("gce.fusions") == ["broken", "fake"]


def test_unknown_name_lists_names_and_suggests_nearest() -> None:
    registry = Registry(
        entries=[
            _entry("gce_key", "helpers.fake_plugins:FakeFusion"),
            _entry("gce_value", "helpers.fake_plugins:FakeFusion"),
        ]
    )
    with pytest.raises(PluginError) as excinfo:
        registry.get("gce.fusions", "gce_kye")
    message = str(excinfo.value)
    assert "Did you mean 'gce_key'" in message
    assert "gce_key, gce_value" in message


def test_unknown_group_is_an_error() -> None:
    with pytest.raises(PluginError, match=r"Did you mean 'gce\.fusions'"):
        Registry(entries=[]).names("gce.fusion")


def test_two_distributions_claiming_one_name_names_both() -> None:
    registry = Registry(
        entries=[
            _entry("dup", "helpers.fake_plugins:FakeFusion", dist="pkg-a"),
            _entry("dup", "helpers.fake_plugins:FakeFusion", dist="pkg-b"),
        ],
        autoload=True,
    )
    with pytest.raises(PluginError) as excinfo:
        registry.names("gce.fusions")
    assert "pkg-a" in str(excinfo.value) and "pkg-b" in str(excinfo.value)


def test_broken_plugin_names_distribution_and_original_exception() -> None:
    registry = Registry(
        entries=[_entry("broken", "helpers.broken_plugin:X", dist="gce-broken", version="9.9")],
        autoload=True,
    )
    with pytest.raises(PluginError) as excinfo:
        registry.get("gce.fusions", "broken")
    message = str(excinfo.value)
    assert "gce-broken" in message and "9.9" in message
    assert "ImportError" in message and "libfancy.so" in message


def test_target_without_config_dataclass_is_rejected() -> None:
    registry = Registry(entries=[_entry("bad", "helpers.fake_plugins:NoConfig")])
    with pytest.raises(PluginError, match="Config"):
        registry.get("gce.fusions", "bad")


def test_autoload_off_keeps_builtins_and_enabled_distributions() -> None:
    entries = [
        _entry("builtin", "helpers.fake_plugins:FakeFusion", dist="gce"),
        _entry("third", "helpers.fake_plugins:FakeFusion", dist="gce-plugin-example"),
    ]
    assert Registry(entries=entries, autoload=False).names("gce.fusions") == ["builtin"]
    enabled = Registry(["gce_plugin_example"], entries=entries, autoload=False)
    assert enabled.names("gce.fusions") == ["builtin", "third"]


def test_autoload_environment_variable(monkeypatch: pytest.MonkeyPatch) -> None:
    entries = [_entry("third", "helpers.fake_plugins:FakeFusion", dist="other")]
    monkeypatch.setenv("GCE_PLUGINS_AUTOLOAD", "0")
    assert Registry(entries=entries).names("gce.fusions") == []
    monkeypatch.setenv("GCE_PLUGINS_AUTOLOAD", "1")
    assert Registry(entries=entries).names("gce.fusions") == ["third"]


def test_build_validates_parameters_and_round_trips() -> None:
    registry = Registry(entries=[_entry("fake", "helpers.fake_plugins:FakeFusion")])
    fusion = registry.build("gce.fusions", {"name": "fake", "feature_dim": 6})
    assert fusion.config.feature_dim == 6
    again = registry.build("gce.fusions", component_node("fake", fusion.config))
    assert again.config == fusion.config


def test_installed_example_plugin_is_discovered() -> None:
    pytest.importorskip("gce_plugin_example")
    registry = Registry()
    assert "gated_pool" in registry.names("gce.fusions")
    assert registry.info("gce.fusions", "gated_pool").distribution == "gce-plugin-example"
