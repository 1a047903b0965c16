"""The plugin in docs/plugins.md works as printed: contract checks pass and it trains.

The test writes every ``<!-- file: PATH -->`` block of the page into a temporary folder and
"installs" it the way pip's editable install does for discovery: a ``*.dist-info`` folder with
the ``entry_points.txt`` that the page's ``pyproject.toml`` declares, on ``sys.path``. gce then
finds the plugin through ``importlib.metadata`` exactly as it finds an installed one (the real
discovery path, distribution name and version included) in milliseconds, where ``pip install``
would cost tens of seconds and touch the shared environment.
"""

from __future__ import annotations

import importlib.util
import re
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from gce import registry
from gce.cli import main
from helpers.tiny_recipes import TINY

REPO = Path(__file__).resolve().parents[1]
PAGE = REPO / "docs" / "plugins.md"
BLOCK = re.compile(r"<!-- file: (?P<path>\S+) -->\n```\w*\n(?P<body>.*?)\n```", re.S)


def entry_points(pyproject: str) -> tuple[str, str, dict[str, dict[str, str]]]:
    """Name, version and entry-point groups of a simple ``pyproject.toml`` (Python 3.10 has no
    tomllib; the page's file uses only ``key = "value"`` lines under section headers)."""
    section, values, groups = "", {}, {}
    for line in pyproject.splitlines():
        if header := re.fullmatch(r"\[(.+)\]", line.strip()):
            section = header[1]
        elif pair := re.fullmatch(r'"?([\w.-]+)"?\s*=\s*"(.*)"', line.strip()):
            group = re.fullmatch(r'project\.entry-points\."(.+)"', section)
            if group:
                groups.setdefault(group[1], {})[pair[1]] = pair[2]
            elif section == "project":
                values[pair[1]] = pair[2]
    return values["name"], values["version"], groups


def page_files() -> dict[str, str]:
    """The files the page prints, by path."""
    return {m["path"]: m["body"] + "\n" for m in BLOCK.finditer(PAGE.read_text())}


@pytest.fixture
def installed_guide_plugin(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    files = page_files()
    root = tmp_path / "my-gce-plugin"
    for path, body in files.items():
        (root / path).parent.mkdir(parents=True, exist_ok=True)
        (root / path).write_text(body)
    name, version, groups = entry_points(files["pyproject.toml"])
    assert groups == {
        "gce.encoders": {"radial_mlp": "my_gce_plugin.configs:RADIAL_MLP"},
        "gce.fusions": {"semantic_gate": "my_gce_plugin.configs:SEMANTIC_GATE"},
    }
    dist_info = root / "src" / f"{name.replace('-', '_')}-{version}.dist-info"
    dist_info.mkdir()
    (dist_info / "METADATA").write_text(
        f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n"
    )
    (dist_info / "entry_points.txt").write_text(
        "".join(
            f"[{group}]\n" + "".join(f"{key} = {target}\n" for key, target in points.items())
            for group, points in groups.items()
        )
    )
    monkeypatch.syspath_prepend(str(root / "src"))
    registry.clear_cache()
    yield root
    registry.clear_cache()
    for name in [m for m in sys.modules if m.split(".")[0] == "my_gce_plugin"]:
        del sys.modules[name]


def test_page_prints_a_whole_plugin() -> None:
    assert set(page_files()) == {
        "pyproject.toml",
        "src/my_gce_plugin/__init__.py",
        "src/my_gce_plugin/configs.py",
        "src/my_gce_plugin/encoder.py",
        "src/my_gce_plugin/fusion.py",
        "tests/test_contract.py",
    }


def test_guide_plugin_imports_only_documented_gce_names() -> None:
    documented = {
        "gce.registry": {"PluginSpec", "Width"},
        "gce.models.interfaces": {"Fusion", "PointEncoder"},
        "gce.testing": {"check_fusion", "check_point_encoder"},
    }
    for path, body in page_files().items():
        for module, names in re.findall(r"^from (gce[\w.]*) import (.+)$", body, re.M):
            used = {name.strip() for name in names.split(",")}
            assert used <= documented.get(module, set()), (path, module, used)


def test_guide_plugin_passes_its_contract_tests(installed_guide_plugin: Path) -> None:
    info = registry.get_registry().info("gce.fusions", "semantic_gate")
    assert (info.distribution, info.version) == ("my-gce-plugin", "0.1.0")
    path = installed_guide_plugin / "tests" / "test_contract.py"
    spec = importlib.util.spec_from_file_location("my_gce_plugin_contract", path)
    assert spec is not None and spec.loader is not None
    contract = importlib.util.module_from_spec(spec)  # by path: other test_contract modules exist
    spec.loader.exec_module(contract)
    contract.test_radial_mlp_contract()
    contract.test_semantic_gate_contract()


def test_guide_plugin_trains_at_tiny_size(
    installed_guide_plugin: Path, synthcat_root: Path, tmp_path: Path
) -> None:
    runs = tmp_path / "runs"
    overrides = [
        *TINY,
        f"paths.runs={runs}",
        f"data.root={synthcat_root}",
        "data.generate=null",
        "~pose.point_encoder",
        "pose.point_encoder={name: radial_mlp}",  # out_dim 48
        "~pose.fusion",
        "pose.fusion={name: semantic_gate, hidden_dim: 16}",  # widths filled in
        "pose.network.feature_dim=64",
        "pose.network.image_feature_dim=16",  # C1 = 64 - 16 = 48
        "pose.image_encoder.dim=24",
        "pose.prior.semantic_dim=24",  # Cs = 24 != C = 64
    ]
    assert main(["config", "recipes/synthcat.yaml", *overrides]) == 0
    assert main(["fit", "recipes/synthcat.yaml", *overrides]) == 0
    saved = sorted(runs.rglob("pose/*/recipe.yaml"))
    text = saved[-1].read_text()
    assert "pose.point_encoder: gce.encoders/radial_mlp from my-gce-plugin 0.1.0" in text
    assert "pose.fusion: gce.fusions/semantic_gate from my-gce-plugin 0.1.0" in text
    assert list((runs / "artifacts" / "pose").glob("*/network.pt"))


def test_guide_plugin_width_mismatch_is_exit_2(
    installed_guide_plugin: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(
        [
            "config",
            "recipes/synthcat.yaml",
            "~pose.point_encoder",
            "pose.point_encoder={name: radial_mlp}",
        ]
    )
    assert code == 2
    err = capsys.readouterr().err
    assert "point encoder 'radial_mlp' (from my-gce-plugin 0.1.0) has out_dim=48" in err
    assert "(set by pose.point_encoder.widths)" in err
    assert "feature_dim - image_feature_dim=64" in err
