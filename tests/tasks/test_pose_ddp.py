"""The ``ddp_sim`` preset trains and validates the pose stage in 2 processes as 1 process.

One process at batch 4 and two ``ddp_spawn`` (gloo) processes at batch 2 each see the same
samples per step (the epoch sampler shards one shuffled order by rank), start from the same
weights, normalise with the same BatchNorm statistics (``sync_batchnorm``: gce's gloo
SyncBatchNorm on CPU), draw the same augmentation per sample (seeded from seed, epoch and
sample index, so augmentation stays on) and follow the same learning-rate schedule, so the
global training loss (the mean over processes) must follow the single-process curve.

Tolerance: relative 1e-4 per step over 4 optimiser steps (float32 sums in another order).

Validation: each process predicts a shard of the validation instances; the table must be the
one process's table (the predictions are gathered before frames are assembled).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import gce.tasks.trainer as trainer_module
from gce.cli import main
from helpers.loss_recorder import GlobalLossRecorder, ValidationRecorder
from helpers.tiny_recipes import TINY_POSE

DDP_SIM = Path(__file__).parents[2] / "recipes" / "trainer" / "ddp_sim.yaml"
TINY_TRAINER = (
    "trainer: {{accelerator: cpu, devices: 1, enable_progress_bar: false, log_every_n_steps: 1}}"
)
COMMON = [
    "pose.epochs=4",  # 6 training frames: one step per epoch at global batch 4
    "data.val_split=null",
    "trainer.deterministic=true",
]
RTOL = 1e-4


def _fit(
    tmp_path: Path,
    root: Path,
    name: str,
    monkeypatch,
    ddp: bool,
    batch: int,
    overrides: tuple[str, ...] = tuple(COMMON),
    record: str = "loss",
) -> list:
    text = TINY_POSE
    if ddp:
        assert TINY_TRAINER in text
        text = f"extends: {DDP_SIM}\n" + text.replace(
            TINY_TRAINER, "trainer: {{enable_progress_bar: false, log_every_n_steps: 1}}"
        )
    recipe = tmp_path / f"{name}.yaml"
    recipe.write_text(text.format(runs=tmp_path / f"runs_{name}", root=root))
    curve = tmp_path / f"{name}.json"
    build = trainer_module.build_trainer

    def with_recorder(*args, callbacks=(), **kwargs):
        if kwargs.get("checkpoints", True):  # the training run, not the one-device test
            recorder = GlobalLossRecorder if record == "loss" else ValidationRecorder
            callbacks = [*callbacks, recorder(curve)]
        return build(*args, callbacks=callbacks, **kwargs)

    monkeypatch.setattr(trainer_module, "build_trainer", with_recorder)
    assert main(["fit", str(recipe), f"data.batch_size={batch}", *overrides]) == 0
    return json.loads(curve.read_text())


def test_ddp_sim_matches_the_single_process_loss_curve(
    tmp_path: Path, synthcat_root: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    single = _fit(tmp_path, synthcat_root, "single", monkeypatch, ddp=False, batch=4)
    ddp = _fit(tmp_path, synthcat_root, "ddp", monkeypatch, ddp=True, batch=2)
    assert len(single) == len(ddp) == 4
    assert len(set(single)) == 4  # the loss moves, so equal curves are not trivially equal
    assert ddp == pytest.approx(single, rel=RTOL)


def test_ddp_sim_validation_table_equals_the_single_process_table(
    tmp_path: Path, synthcat_root: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Validation on: each process scores its shard of the val instances (interleaved by rank,
    # so one frame's objects land on both); the table must be that of all frames.
    overrides = (
        "pose.epochs=1",
        "data.augment_train.photometric=false",
        "data.augment_train.geometric=false",
        "trainer.deterministic=true",
    )
    runs = {
        name: _fit(tmp_path, synthcat_root, name, monkeypatch, ddp, batch, overrides, "val")
        for name, ddp, batch in (("single", False, 4), ("ddp", True, 2))
    }
    single, ddp = runs["single"], runs["ddp"]
    assert len(single) == len(ddp) == 1
    assert single[0] and set(ddp[0]) == set(single[0])
    assert any(0.0 < value < 100.0 for value in single[0].values())  # not trivially equal
    assert ddp[0] == pytest.approx(single[0], rel=1e-9, abs=1e-9)
