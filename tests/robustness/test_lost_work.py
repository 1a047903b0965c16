"""Lost work: an interrupted ``gce fit`` always leaves what it finished, and says so truly.

``last.ckpt`` is written at the end of every training epoch whatever the validation cadence
(``pose.val_every_n_epochs``), and the interrupt message never claims both "N epochs done"
and "no epoch had finished".
"""

from __future__ import annotations

import signal
from collections.abc import Callable
from pathlib import Path

import lightning.pytorch as pl
import pytest
import resume_stage
import torch
from test_resume import SignalAt, artifact_dir, assert_same_state, run_dirs

from gce.cli import main
from gce.pipeline import runner as pipeline
from gce.tasks import trainer as trainer_module

RECIPE = """stages: [pose]
paths: {{runs: {runs}}}
trainer: {{accelerator: cpu, devices: 1, enable_progress_bar: false, log_every_n_steps: 1}}
pose: {{epochs: {epochs}, seed: 3, checkpoint_every_n_epochs: null, val_every_n_epochs: 25}}
"""


@pytest.fixture
def validated(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Callable[[Path, int], Path]:
    """A recipe of the linear stage that validates only every 25 epochs."""
    monkeypatch.setattr(pipeline, "STAGES", {"pose": "resume_stage:ValidatedLinearPose"})

    def write(runs: Path, epochs: int = 4) -> Path:
        recipe = tmp_path / "validated.yaml"
        recipe.write_text(RECIPE.format(runs=runs, epochs=epochs))
        return recipe

    return write


@pytest.fixture
def with_callback(monkeypatch: pytest.MonkeyPatch) -> Callable[[pl.Callback | None], None]:
    """Add a callback to every Trainer the stages build (None: stop adding it)."""
    original = trainer_module.build_trainer

    def install(callback: pl.Callback | None) -> None:
        def build(*args, callbacks=(), **kwargs):
            extra = [callback] if callback is not None else []
            return original(*args, callbacks=[*callbacks, *extra], **kwargs)

        monkeypatch.setattr(trainer_module, "build_trainer", build)

    return install


def test_last_checkpoint_is_written_every_epoch_when_validation_is_rarer(
    tmp_path: Path, validated, with_callback, capsys: pytest.CaptureFixture[str]
) -> None:
    """val_every_n_epochs 25, interrupt in epoch 3: last.ckpt holds epoch 2, resume is exact."""
    full = validated(tmp_path / "full")
    assert main(["fit", str(full)]) == 0
    recipe = validated(tmp_path / "cut")
    with_callback(SignalAt(signal.SIGINT, epoch=2, batch=1))
    capsys.readouterr()
    assert main(["fit", str(recipe)]) == 130
    err = " ".join(capsys.readouterr().err.split())
    (run_dir,) = run_dirs(tmp_path / "cut", "validated")
    checkpoint = run_dir / "checkpoints" / "last.ckpt"
    assert checkpoint.is_file()
    assert torch.load(checkpoint, map_location="cpu", weights_only=False)["epoch"] == 1
    assert "(2 of 4 epochs done)" in err
    assert f"the last epoch-boundary checkpoint is {checkpoint}" in err
    assert "no epoch had finished" not in err

    with_callback(None)
    assert main(["fit", str(recipe), "--resume"]) == 0
    assert_same_state(
        artifact_dir(tmp_path / "full") / resume_stage.WEIGHTS_FILE,
        artifact_dir(tmp_path / "cut") / resume_stage.WEIGHTS_FILE,
    )


def test_message_never_says_epochs_done_and_none_finished(
    tmp_path: Path, validated, with_callback, capsys: pytest.CaptureFixture[str]
) -> None:
    """Epochs finished but their checkpoint was deleted: the message says exactly that."""

    class DeleteThenSignal(pl.Callback):
        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
            if trainer.current_epoch == 2 and batch_idx == 0:
                for file in Path(trainer.default_root_dir).glob("checkpoints/*.ckpt"):
                    file.unlink()
                signal.raise_signal(signal.SIGTERM)

    recipe = validated(tmp_path / "runs")
    with_callback(DeleteThenSignal())
    assert main(["fit", str(recipe)]) == 143
    err = " ".join(capsys.readouterr().err.split())
    assert "(2 of 4 epochs done)" in err
    assert "no epoch had finished" not in err
    assert "does not exist, so the finished epochs cannot be continued" in err
