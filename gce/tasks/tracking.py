"""Experiment tracking: a CSV log for every run, wandb when the recipe switches it on.

wandb runs offline unless the recipe's ``tracking.mode`` or the ``WANDB_MODE`` environment
variable says otherwise (``WANDB_MODE`` wins, so CI's ``WANDB_MODE=disabled`` always holds).
The run name is the recipe name with its overrides' short labels (a whole component node shows
as its ``name``; :func:`gce.pipeline.runner.run_name`), or a sweep point's name; ``group`` is
the recipe run (or the sweep, via ``GCE_WANDB_GROUP``); ``job_type`` is the stage; the full
resolved recipe is the config, with ``gce_plugins``: the distribution and version of every
component the recipe names. Offline runs land in ``<run dir>/wandb/`` (docs/experiments.md
says how to sync them).
"""

from __future__ import annotations

import logging
import os
import warnings
from pathlib import Path
from typing import Any

from lightning.pytorch.loggers import CSVLogger, Logger

from gce.config.recipe import LoadedRecipe, plugin_versions

GROUP_ENV = "GCE_WANDB_GROUP"


def wandb_mode(loaded: LoadedRecipe) -> str:
    """Return the effective wandb mode: ``WANDB_MODE`` if set, else the recipe's."""
    return os.environ.get("WANDB_MODE") or loaded.recipe.tracking.mode


_LIGHTNING_TIPS = (
    "Tip: For seamless cloud uploads and versioning",  # litmodels
    "Tip: For seamless cloud logging and experiment tracking",  # litlogger (Lightning 2.6)
)
_LOG_DIR_WARNING = r"Experiment logs directory .* exists and is not empty"


class _DropLightningTips(logging.Filter):
    """Lightning advertises its cloud services at every ``fit``; gce uploads nothing."""

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        return not any(tip in message for tip in _LIGHTNING_TIPS)


logging.getLogger("lightning.pytorch.utilities.rank_zero").addFilter(_DropLightningTips())


class RunDirCSVLogger(CSVLogger):
    """Lightning's CSV logger writing ``metrics.csv`` straight into gce's run directory.

    The run directory already holds gce's own files (``recipe.yaml``, ``run.json``) when the
    logger starts, which Lightning would report as "log directory exists and is not empty"
    at every stage; the warning is meaningless here and is not shown.
    """

    @property
    def experiment(self) -> Any:
        """The CSV writer, created without the non-empty-directory warning."""
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=_LOG_DIR_WARNING)
            return super().experiment


def make_loggers(loaded: LoadedRecipe, stage: str, run_dir: Path, run_name: str) -> list[Logger]:
    """Return the Lightning loggers of one stage run.

    Args:
        loaded: The validated recipe.
        stage: Stage name (wandb ``job_type``).
        run_dir: The run directory; ``metrics.csv`` is written there.
        run_name: Run name (recipe + labelled overrides, or the sweep point's name).
    """
    loggers: list[Logger] = [RunDirCSVLogger(save_dir=str(run_dir), name="", version="")]
    tracking = loaded.recipe.tracking
    if tracking.wandb:
        from lightning.pytorch.loggers import WandbLogger

        group = os.environ.get(GROUP_ENV) or run_name
        options: dict[str, Any] = {
            "name": f"{run_name} [{stage}]",
            "project": tracking.project,
            "group": group,
            "job_type": stage,
            "save_dir": str(run_dir),
            "mode": wandb_mode(loaded),
            "config": {
                **loaded.data,
                "gce_plugins": plugin_versions(loaded.recipe, loaded.registry),
            },
            "tags": list(tracking.tags),
        }
        if tracking.entity:
            options["entity"] = tracking.entity
        loggers.append(WandbLogger(**options))
    return loggers
