"""The entry-point registry: lookup, provenance, errors, autoload switch."""

from __future__ import annotations

from importlib.metadata import EntryPoint

import pytest

from gce.errors import PluginError
from gce.registry import PLUGIN_API_VERSION, Registry, component_node, declared_widths
from helpers.fake_plugins import FakeFusion
from helpers.fake_specs import LightConfig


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


def _clash() -> Registry:
    return Registry(
        entries=[
            _entry("dup", "helpers.fake_plugins:FakeFusion", dist="pkg-a"),
            _entry("dup", "helpers.fake_specs:LIGHT", dist="pkg-b", version="2.0"),
            _entry("solo", "helpers.fake_plugins:FakeFusion", dist="pkg-a"),
        ],
        autoload=True,
    )


def test_a_clash_keeps_the_group_usable_and_lists_both() -> None:
    registry = _clash()
    assert registry.names("gce.fusions") == ["dup", "solo"]
    assert registry.get("gce.fusions", "solo") is FakeFusion
    both = [(i.name, i.distribution) for i in registry.infos("gce.fusions")]
    assert both == [("dup", "pkg-a"), ("dup", "pkg-b"), ("solo", "pkg-a")]


def test_a_clash_asks_the_recipe_key_for_a_distribution() -> None:
    with pytest.raises(PluginError) as excinfo:
        _clash().validate("gce.fusions", {"name": "dup"}, path="pose.fusion")
    message = str(excinfo.value)
    assert "'pkg-a'" in message and "'pkg-b'" in message
    assert message.startswith("pose.fusion:")
    assert "pose.fusion.distribution" in message


def test_distribution_key_chooses_between_providers() -> None:
    registry = _clash()
    config = registry.validate("gce.fusions", {"name": "dup", "distribution": "pkg-b"})
    assert config == LightConfig()
    assert registry.info("gce.fusions", "dup", "pkg_b").version == "2.0"  # normalised name
    fusion = registry.build(
        "gce.fusions", {"name": "dup", "distribution": "pkg-a", "feature_dim": 3}
    )
    assert isinstance(fusion, FakeFusion) and fusion.config.feature_dim == 3
    assert fusion.gce_plugin_info.distribution == "pkg-a"
    with pytest.raises(PluginError, match="not registered by distribution 'pkg-c'"):
        registry.validate("gce.fusions", {"name": "dup", "distribution": "pkg-c"})


def test_a_spec_is_read_without_importing_its_implementation() -> None:
    registry = Registry(entries=[_entry("light", "helpers.fake_specs:LIGHT", dist="pkg")])
    spec = registry.spec("gce.fusions", "light")
    assert spec.config is LightConfig and spec.trait("prototype_tokens") == "value"
    assert declared_widths(spec, LightConfig(feature_dim=6)) == {
        "feature_dim": 6,
        "global_feature_dim": 4,
    }
    assert registry.validate("gce.fusions", {"name": "light", "context": 9}).context == 9
    with pytest.raises(PluginError, match="failed to import its implementation"):
        registry.get("gce.fusions", "light")  # helpers.broken_plugin raises at import


def test_implementation_must_use_the_declared_config() -> None:
    registry = Registry(entries=[_entry("odd", "helpers.fake_specs:MISMATCHED", dist="pkg")])
    with pytest.raises(PluginError, match="declared config"):
        registry.get("gce.fusions", "odd")


@pytest.mark.parametrize(
    ("target", "expected"),
    [
        ("helpers.fake_specs:FUTURE", r"built for gce plugin API >=2,<3; this gce provides"),
        ("helpers.fake_specs:UNDECLARED", "declares no plugin API version"),
    ],
)
def test_plugin_built_for_another_api_is_refused(target: str, expected: str) -> None:
    registry = Registry(entries=[_entry("p", target, dist="pkg-x", version="3.1")])
    with pytest.raises(PluginError, match=expected) as excinfo:
        registry.validate("gce.fusions", {"name": "p"})
    assert "pkg-x" in str(excinfo.value) and PLUGIN_API_VERSION in str(excinfo.value)


def test_builtins_need_no_api_declaration() -> None:
    registry = Registry(entries=[_entry("p", "helpers.fake_specs:UNDECLARED", dist="gce")])
    assert registry.spec("gce.fusions", "p").plugin_api is None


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
