"""Build the Lightning ``Trainer`` of a stage run from the recipe's ``trainer:`` section.

Scaling out is configuration of Lightning's own strategies (``ddp``, ``ddp_spawn``, SLURM,
torchrun) — the recipes in ``recipes/trainer/`` are presets of this section — never code of
ours. Every run writes ``last.ckpt`` (plus periodic checkpoints when asked) and a CSV log into
its run directory; wandb joins when the recipe's tracking says so. Training runs reseed the
global generators per epoch and report interrupts (:mod:`gce.tasks.resume`), so
``gce fit --resume`` continues from ``last.ckpt`` exactly.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
from lightning.fabric.utilities.exceptions import MisconfigurationException
from lightning.pytorch.callbacks import Callback, ModelCheckpoint

from gce.config.recipe import LoadedRecipe
from gce.errors import RecipeError
from gce.tasks.layer_sync import layer_sync_for
from gce.tasks.resume import EpochSeed, InterruptReport
from gce.tasks.tracking import make_loggers


def build_trainer(
    loaded: LoadedRecipe,
    stage: str,
    run_dir: Path,
    run_name: str,
    max_epochs: int,
    callbacks: Sequence[Callback] = (),
    checkpoint_every_n_epochs: int | None = None,
    checkpoints: bool = True,
    find_unused_parameters: bool = False,
    **overrides: Any,
) -> pl.Trainer:
    """Return a Trainer configured by the recipe for one stage run.

    Args:
        loaded: The validated recipe.
        stage: Stage name (logger job type).
        run_dir: Run directory; checkpoints go to ``run_dir/checkpoints``.
        run_name: Logger run name.
        max_epochs: The stage's epoch budget.
        callbacks: Extra callbacks.
        checkpoint_every_n_epochs: Also keep a checkpoint every n epochs (None: last only).
        checkpoints: Write checkpoints at all (off for evaluation-only runs).
        find_unused_parameters: The model may leave parameters unused in a step (per-category
            encoders): a ``ddp``/``ddp_spawn`` strategy becomes Lightning's
            ``*_find_unused_parameters_true`` variant.
        **overrides: Trainer arguments that win over the recipe (e.g. ``devices=1`` for a
            single-device test run).
    """
    config = loaded.recipe.trainer
    savers: list[Callback] = []
    if checkpoints:
        # last.ckpt after every training epoch, replaced atomically (Lightning >= 2.6 writes
        # save_last only when a top-k checkpoint was saved, so it is the top-1 file under that
        # name). save_on_train_epoch_end: by default ModelCheckpoint saves at the end of
        # validation whenever check_val_every_n_epoch != 1, so with validation every 25 epochs
        # an interrupt in epoch 13 would find no checkpoint at all.
        savers.append(
            ModelCheckpoint(
                dirpath=run_dir / "checkpoints",
                filename="last",
                save_top_k=1,
                every_n_epochs=1,
                enable_version_counter=False,
                save_on_train_epoch_end=True,
            )
        )
    if checkpoints and checkpoint_every_n_epochs:
        savers.append(
            ModelCheckpoint(
                dirpath=run_dir / "checkpoints",
                filename="epoch{epoch:04d}",
                auto_insert_metric_name=False,
                save_top_k=-1,
                every_n_epochs=checkpoint_every_n_epochs,
                save_on_train_epoch_end=True,
            )
        )
    all_callbacks: list[Callback] = [*savers, *callbacks]
    if checkpoints:  # exact `gce fit --resume`; the pipeline has seeded torch with the stage seed
        import torch

        all_callbacks += [EpochSeed(torch.initial_seed()), InterruptReport()]
    if config.enable_progress_bar:
        from lightning.pytorch.callbacks import RichProgressBar

        all_callbacks.append(RichProgressBar(leave=True))
    strategy = config.strategy
    if find_unused_parameters and strategy in _FIND_UNUSED:
        strategy = f"{strategy}_find_unused_parameters_true"
    arguments: dict[str, Any] = {
        "accelerator": config.accelerator,
        "devices": config.devices,
        "strategy": strategy,
        "num_nodes": config.num_nodes,
        "precision": config.precision,
        "sync_batchnorm": config.sync_batchnorm,
        "deterministic": config.deterministic,
        "log_every_n_steps": config.log_every_n_steps,
        "num_sanity_val_steps": config.num_sanity_val_steps,
        "enable_progress_bar": config.enable_progress_bar,
        "max_epochs": max_epochs,
        "default_root_dir": str(run_dir),
        "logger": make_loggers(loaded, stage, run_dir, run_name),
        "callbacks": all_callbacks,
        "enable_model_summary": False,
        "enable_checkpointing": checkpoints,
        # gce's EpochSampler shards by rank and seeds by epoch itself (exact resume)
        "use_distributed_sampler": False,
    }
    if config.limit_train_batches is not None:
        arguments["limit_train_batches"] = config.limit_train_batches
    if config.limit_val_batches is not None:
        arguments["limit_val_batches"] = config.limit_val_batches
    arguments.update(overrides)
    if arguments["sync_batchnorm"]:
        # torch's SyncBatchNorm is GPU-only; CPU (gloo) processes sync with our plugin
        plugin = layer_sync_for(_resolved_accelerator(str(arguments["accelerator"])))
        if plugin is not None:
            arguments["sync_batchnorm"] = False
            arguments["plugins"] = [*arguments.get("plugins", []), plugin]
    try:
        return pl.Trainer(**arguments)
    except (MisconfigurationException, ValueError) as error:
        source = loaded.source
        raise RecipeError(
            f"{source}: Lightning {pl.__version__} does not accept the trainer settings "
            f"(accelerator={config.accelerator!r}, devices={config.devices!r}, "
            f"strategy={config.strategy!r}, precision={config.precision!r}, "
            f"num_nodes={config.num_nodes}): {error} Change the recipe's trainer section or "
            f"override it (e.g. trainer.accelerator=cpu trainer.devices=1); `gce config {source}` "
            "prints the resolved values."
        ) from error


_FIND_UNUSED = ("ddp", "ddp_spawn", "ddp_fork", "ddp_notebook")
"""Strategies Lightning registers with a ``_find_unused_parameters_true`` variant."""


def _resolved_accelerator(accelerator: str) -> str:
    """``auto`` resolved for the BatchNorm choice: ``gpu`` when CUDA is available, else ``cpu``."""
    if accelerator != "auto":
        return accelerator
    import torch

    return "gpu" if torch.cuda.is_available() else "cpu"
