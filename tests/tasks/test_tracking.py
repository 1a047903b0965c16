"""Tracking: CSV always, wandb only when switched on, WANDB_MODE wins over the recipe."""

from __future__ import annotations

from pathlib import Path

import pytest
from lightning.pytorch.loggers import CSVLogger

from gce.config.recipe import load_recipe
from gce.tasks.tracking import make_loggers, wandb_mode


@pytest.fixture
def recipe(tmp_path: Path, fake_registry) -> Path:
    path = tmp_path / "r.yaml"
    path.write_text("tracking: {mode: offline, project: gce-test}\n")
    return path


def test_csv_only_by_default(recipe: Path, tmp_path: Path) -> None:
    loggers = make_loggers(load_recipe(recipe), "pose", tmp_path / "run", "r")
    assert len(loggers) == 1 and isinstance(loggers[0], CSVLogger)
    loggers[0].log_metrics({"loss": 1.0}, step=0)
    loggers[0].save()
    assert (tmp_path / "run" / "metrics.csv").read_text().startswith("loss,step")


def test_wandb_mode_environment_wins(
    recipe: Path, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    loaded = load_recipe(recipe, ["tracking.wandb=true"])
    monkeypatch.setenv("WANDB_MODE", "disabled")
    assert wandb_mode(loaded) == "disabled"
    monkeypatch.delenv("WANDB_MODE")
    assert wandb_mode(loaded) == "offline"
    monkeypatch.setenv("WANDB_MODE", "disabled")
    loggers = make_loggers(loaded, "shape_stage1", tmp_path / "run", "r pose.epochs=2")
    wandb_logger = loggers[1]
    assert wandb_logger._wandb_init["group"] == "r pose.epochs=2"
    assert wandb_logger._wandb_init["job_type"] == "shape_stage1"
    assert wandb_logger._wandb_init["config"]["tracking"]["project"] == "gce-test"


def test_csv_logger_in_a_run_dir_with_gce_files_does_not_warn(tmp_path: Path) -> None:
    import logging
    import warnings

    from gce.tasks.tracking import RunDirCSVLogger

    (tmp_path / "recipe.yaml").write_text("name: x\n")
    logger = RunDirCSVLogger(save_dir=str(tmp_path), name="", version="")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        logger.log_metrics({"loss": 1.0}, step=0)
        logger.save()
    assert (tmp_path / "metrics.csv").is_file()
    for tip in (
        "💡 Tip: For seamless cloud uploads and versioning, try installing litmodels",
        "💡 Tip: For seamless cloud logging and experiment tracking, try installing litlogger",
    ):
        record = logging.LogRecord(
            "lightning.pytorch.utilities.rank_zero", logging.INFO, "", 0, tip, None, None
        )
        assert not logging.getLogger("lightning.pytorch.utilities.rank_zero").filter(record)


def test_wandb_config_names_the_plugin_versions(tmp_path: Path, fake_registry) -> None:
    path = tmp_path / "r.yaml"
    path.write_text(
        "pose:\n  image_encoder: {name: fake_points}\n"
        "  point_encoder: {name: fake_points, out_dim: 128}\n"
        "  prior: {name: fake_prior}\n  fusion: {name: fake_fusion, feature_dim: 256}\n"
    )
    loaded = load_recipe(path, ["tracking.wandb=true"])
    config = make_loggers(loaded, "pose", tmp_path / "run", "r")[1]._wandb_init["config"]
    assert (
        "pose.point_encoder: gce.encoders/fake_points from built-in 0.1.0"
        in (config["gce_plugins"])
    )
