"""The ``ddp_sim`` preset trains the pose stage in 2 processes as 1 process at equal global batch.

One process at batch 4 and two ``ddp_spawn`` (gloo) processes at batch 2 each see the same
samples per step (the epoch sampler shards one shuffled order by rank), start from the same
weights, normalise with the same BatchNorm statistics (``sync_batchnorm``: gce's gloo
SyncBatchNorm on CPU) and follow the same learning-rate schedule, so the global training loss
(the mean over processes) must follow the single-process curve. Augmentation is off: its
draws are seeded per batch shard (first sample index), so two shards of B/2 draw other,
equally distributed, augmentations than one batch of B.

Tolerance: relative 1e-4 per step over 4 optimiser steps (float32 sums in another order; the
measured maximum deviation is ≈3e-6 relative, 4e-5 absolute on a loss of ≈16).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import gce.tasks.trainer as trainer_module
from gce.cli import main
from helpers.loss_recorder import GlobalLossRecorder
from helpers.tiny_recipes import TINY_POSE

DDP_SIM = Path(__file__).parents[2] / "recipes" / "trainer" / "ddp_sim.yaml"
TINY_TRAINER = (
    "trainer: {{accelerator: cpu, devices: 1, enable_progress_bar: false, log_every_n_steps: 1}}"
)
COMMON = [
    "pose.epochs=4",  # 6 training frames: one step per epoch at global batch 4
    "data.val_split=null",
    "data.augment_train.photometric=false",
    "data.augment_train.geometric=false",
    "trainer.deterministic=true",
]
RTOL = 1e-4


def _fit(tmp_path: Path, root: Path, name: str, monkeypatch, ddp: bool, batch: int) -> list[float]:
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
            callbacks = [*callbacks, GlobalLossRecorder(curve)]
        return build(*args, callbacks=callbacks, **kwargs)

    monkeypatch.setattr(trainer_module, "build_trainer", with_recorder)
    assert main(["fit", str(recipe), f"data.batch_size={batch}", *COMMON]) == 0
    return json.loads(curve.read_text())


def test_ddp_sim_matches_the_single_process_loss_curve(
    tmp_path: Path, synthcat_root: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    single = _fit(tmp_path, synthcat_root, "single", monkeypatch, ddp=False, batch=4)
    ddp = _fit(tmp_path, synthcat_root, "ddp", monkeypatch, ddp=True, batch=2)
    assert len(single) == len(ddp) == 4
    assert len(set(single)) == 4  # the loss moves, so equal curves are not trivially equal
    assert ddp == pytest.approx(single, rel=RTOL)
