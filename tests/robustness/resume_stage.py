"""A fast Lightning-trained stand-in for the pose stage, for interrupt and resume tests.

:class:`LinearPose` fits a linear regression with SGD + momentum (optimiser state that an exact
resume must restore) on noisy samples drawn from ``(seed, epoch, index)`` through gce's
:class:`~gce.data.datasets.EpochSampler`, with the real :func:`~gce.tasks.trainer.build_trainer`
(so ``last.ckpt`` after every epoch) and ``Trainer.fit(ckpt_path=context.resume_from)``, as the
real stages do. ``GCE_TEST_STEP_SLEEP`` (seconds per step) slows it down so a test can send a
signal mid-run. :func:`main` runs ``gce fit`` with it registered as the ``pose`` stage.
"""

from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from gce.data.datasets import EpochSampler
from gce.pipeline.runner import Stage, StageContext

STAGES = {"pose": "resume_stage:LinearPose"}
"""``gce.pipeline.runner.STAGES`` for a recipe of the linear stage."""

SAMPLES, FEATURES, BATCH = 24, 6, 4
WEIGHTS_FILE = "weights.pt"


class _Noisy(Dataset):
    """``(x, y)`` with ``y = x·w + noise``, every draw seeded from (seed, epoch, index)."""

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.true = np.linspace(-1.0, 1.0, FEATURES).astype(np.float32)

    def __len__(self) -> int:
        return SAMPLES

    def __getitem__(self, key: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        epoch, index = key
        rng = np.random.default_rng([self.seed, epoch, index])
        x = rng.standard_normal(FEATURES).astype(np.float32)
        y = np.float32(x @ self.true + 0.1 * rng.standard_normal())
        return torch.from_numpy(x), torch.tensor([y])


class _Regression(pl.LightningModule):
    def __init__(self) -> None:
        super().__init__()
        self.layer = torch.nn.Linear(FEATURES, 1)
        self.sleep = float(os.environ.get("GCE_TEST_STEP_SLEEP", "0"))

    def training_step(self, batch: tuple[torch.Tensor, torch.Tensor], batch_idx: int) -> Any:
        if self.sleep:
            time.sleep(self.sleep)
        x, y = batch
        loss = torch.nn.functional.mse_loss(self.layer(x), y)
        self.log("train/loss", loss, on_step=True, on_epoch=True)
        return loss

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.SGD(self.parameters(), lr=0.05, momentum=0.9)


class LinearPose(Stage):
    """Trains :class:`_Regression` for ``pose.epochs`` epochs; the artifact is its weights."""

    name = "pose"

    def config(self) -> Any:
        return self.loaded.recipe.pose

    def data_paths(self) -> list[Path]:
        return []

    def run(self, context: StageContext) -> dict[str, Any]:
        from gce.tasks.trainer import build_trainer

        pose = self.loaded.recipe.pose
        module = _Regression()
        loader = DataLoader(
            _Noisy(context.seed),
            batch_size=BATCH,
            sampler=EpochSampler(SAMPLES, shuffle=True, seed=context.seed),
        )
        trainer = build_trainer(
            self.loaded, self.name, context.run_dir, context.run_name, pose.epochs
        )
        trainer.fit(module, train_dataloaders=loader, ckpt_path=context.resume_from)
        torch.save(module.state_dict(), context.artifact_dir / WEIGHTS_FILE)
        return {"loss": float(trainer.callback_metrics["train/loss_epoch"])}


class _ValidatedRegression(_Regression):
    def validation_step(self, batch: tuple[torch.Tensor, torch.Tensor], batch_idx: int) -> Any:
        x, y = batch
        self.log("val/loss", torch.nn.functional.mse_loss(self.layer(x), y))


class ValidatedLinearPose(LinearPose):
    """:class:`LinearPose` that validates every ``pose.val_every_n_epochs`` epochs."""

    def run(self, context: StageContext) -> dict[str, Any]:
        from gce.tasks.trainer import build_trainer

        pose = self.loaded.recipe.pose
        module = _ValidatedRegression()
        loader = DataLoader(
            _Noisy(context.seed),
            batch_size=BATCH,
            sampler=EpochSampler(SAMPLES, shuffle=True, seed=context.seed),
        )
        validation = DataLoader(
            _Noisy(context.seed + 1),
            batch_size=BATCH,
            sampler=EpochSampler(BATCH, shuffle=False, seed=context.seed),
        )
        trainer = build_trainer(
            self.loaded,
            self.name,
            context.run_dir,
            context.run_name,
            pose.epochs,
            check_val_every_n_epoch=pose.val_every_n_epochs,
            num_sanity_val_steps=0,
        )
        trainer.fit(
            module,
            train_dataloaders=loader,
            val_dataloaders=validation,
            ckpt_path=context.resume_from,
        )
        torch.save(module.state_dict(), context.artifact_dir / WEIGHTS_FILE)
        return {"loss": float(trainer.callback_metrics["train/loss_epoch"])}


class KilledMidWrite(LinearPose):
    """Writes half an artifact, then dies by SIGKILL (no clean-up code can run)."""

    def run(self, context: StageContext) -> dict[str, Any]:
        (context.artifact_dir / WEIGHTS_FILE).write_bytes(b"half a file")
        os.kill(os.getpid(), signal.SIGKILL)
        raise AssertionError("unreachable")


def main(argv: list[str]) -> int:
    """``python resume_stage.py fit RECIPE ...``: the gce CLI with :data:`STAGES`."""
    sys.path.insert(0, str(Path(__file__).parent))
    from gce.cli import main as gce_main
    from gce.pipeline import runner as pipeline

    pipeline.STAGES = dict(STAGES)
    return gce_main(argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
