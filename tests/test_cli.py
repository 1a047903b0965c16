"""The `gce` command line: verbs, exit codes, error output, in-process and as `python -m gce`."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from gce import __version__, cli
from gce.errors import UserError


def test_help_lists_verbs(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    for verb in ("plugins", "config", "evaluate", "data"):
        assert verb in out


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"gce {__version__}"


def test_unknown_verb_suggests(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["plugin"]) == 2
    err = capsys.readouterr().err
    assert "Did you mean 'gce plugins'" in err and "Traceback" not in err


def test_plugins_table_shows_groups_and_distributions(capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("gce_plugin_example")
    assert cli.main(["plugins"]) == 0
    out = capsys.readouterr().out
    assert "gated_pool" in out and "gce-plugin-example" in out and "pointmlp_lite" in out
    assert cli.main(["plugins", "--group", "gce.fusions"]) == 0
    out = capsys.readouterr().out
    assert "gated_pool" in out and "pointmlp_lite" not in out


def test_plugins_bad_group_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["plugins", "--group", "gce.nothing"]) == 2


def test_config_prints_resolved_recipe(
    tmp_path: Path, fake_registry, capsys: pytest.CaptureFixture[str]
) -> None:
    recipe = tmp_path / "r.yaml"
    recipe.write_text(
        "seed: 4\ndescription: seed ${seed}\npose:\n"
        "  image_encoder: {name: fake_points}\n"
        "  point_encoder: {name: fake_points}\n  prior: {name: fake_prior}\n"
        "  fusion: {name: fake_fusion}\n  network: {feature_dim: 8, image_feature_dim: 4}\n"
    )
    assert cli.main(["config", str(recipe), "pose.epochs=2", "--out", str(tmp_path / "o")]) == 0
    out = capsys.readouterr().out
    assert "description: seed 4" in out and "epochs: 2" in out
    assert (tmp_path / "o" / "recipe.yaml").is_file()


def test_user_error_exits_2_without_traceback(
    tmp_path: Path, fake_registry, capsys: pytest.CaptureFixture[str]
) -> None:
    recipe = tmp_path / "r.yaml"
    recipe.write_text("sed: 1\n")
    assert cli.main(["config", str(recipe)]) == 2
    err = capsys.readouterr().err
    assert "sed" in err and "Did you mean 'seed'" in err and "Traceback" not in err
    assert cli.main(["--debug", "config", str(recipe)]) == 2
    assert "Traceback" in capsys.readouterr().err


def test_internal_error_exits_1(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    def explode(_args: object) -> int:
        raise RuntimeError("boom")

    def user_mistake(_args: object) -> int:
        raise UserError("bad input file x.png")

    from gce.commands import plugins

    monkeypatch.setattr(plugins, "run", explode)
    assert cli.main(["plugins"]) == 1
    err = capsys.readouterr().err
    assert "RuntimeError: boom" in err and "internal error" in err
    monkeypatch.setattr(plugins, "run", user_mistake)
    assert cli.main(["plugins"]) == 2
    assert "error: bad input file x.png" in capsys.readouterr().err


def test_data_without_subverb_lists_subverbs(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["data"]) == 2
    assert "synth" in capsys.readouterr().out


def test_python_dash_m_gce() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "gce", "--version"], capture_output=True, text=True, check=False
    )
    assert result.returncode == 0 and result.stdout.strip() == f"gce {__version__}"
