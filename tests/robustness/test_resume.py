"""Faults during ``gce fit`` (docs/robustness.md): SIGINT / SIGTERM stop a stage with a resumable
checkpoint and a clear message, ``--resume`` reaches exactly what an uninterrupted run gives,
and a stage killed mid-write leaves nothing the next run reuses.

A sweep surviving a failing point, in tests/experiments/test_sweep.py:
test_failing_point_is_reported_and_the_rest_finish and
test_real_sweep_runs_points_as_processes_resumes_and_compares.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import lightning.pytorch as pl
import pytest
import resume_stage
import torch

from gce.cli import main
from gce.pipeline import runner as pipeline
from gce.tasks import trainer as trainer_module

LINEAR_RECIPE = """stages: [pose]
paths: {{runs: {runs}}}
trainer: {{accelerator: cpu, devices: 1, enable_progress_bar: false, log_every_n_steps: 1}}
pose: {{epochs: {epochs}, seed: 3, checkpoint_every_n_epochs: null}}
"""


class SignalAt(pl.Callback):
    """Send a real ``signum`` to this process after batch ``batch`` of epoch ``epoch``."""

    def __init__(self, signum: int, epoch: int, batch: int = 0) -> None:
        self.signum, self.epoch, self.batch = signum, epoch, batch

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if trainer.current_epoch == self.epoch and batch_idx == self.batch:
            os.kill(os.getpid(), self.signum)


@pytest.fixture
def with_callback(monkeypatch: pytest.MonkeyPatch) -> Callable[[pl.Callback | None], None]:
    """Add a callback to every Trainer the stages build (None: stop adding it)."""
    original = trainer_module.build_trainer

    def install(callback: pl.Callback | None) -> None:
        def build(*args, callbacks=(), **kwargs):
            extra = [callback] if callback is not None and kwargs.get("checkpoints", True) else []
            return original(*args, callbacks=[*callbacks, *extra], **kwargs)

        monkeypatch.setattr(trainer_module, "build_trainer", build)

    return install


def artifact_dir(runs: Path, stage: str = "pose") -> Path:
    (found,) = [p for p in (runs / "artifacts" / stage).iterdir() if not p.name.startswith(".")]
    return found


def run_dirs(runs: Path, recipe: str, stage: str = "pose") -> list[Path]:
    return sorted((runs / recipe / stage).iterdir())


def assert_same_state(a: Path, b: Path) -> None:
    first = torch.load(a, map_location="cpu", weights_only=True)
    second = torch.load(b, map_location="cpu", weights_only=True)
    assert first.keys() == second.keys()
    for key in first:
        assert torch.equal(first[key], second[key]), key


def assert_interrupt_message(err: str, name: str, recipe: Path, checkpoint: Path) -> None:
    assert f"error: interrupted by {name} during stage 'pose'" in err
    assert f"the last epoch-boundary checkpoint is {checkpoint}" in err
    assert f"gce fit {recipe}" in err and "--resume` continues from it" in err
    assert "Traceback" not in err


# ----------------------------------------------------------------------------- the pose stage
def test_sigterm_then_resume_reaches_the_uninterrupted_pose_result_exactly(
    tmp_path: Path,
    synthcat_root: Path,
    with_callback,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Tiny pose stage, 2 epochs: uninterrupted vs SIGTERM in epoch 2 + ``--resume``."""
    from helpers.tiny_recipes import TINY_POSE

    recipe = tmp_path / "tiny.yaml"
    recipe.write_text(TINY_POSE.format(runs=tmp_path / "unused", root=synthcat_root))
    full, cut = tmp_path / "full", tmp_path / "cut"
    assert main(["fit", str(recipe), f"paths.runs={full}"]) == 0
    with_callback(SignalAt(signal.SIGTERM, epoch=1))
    capsys.readouterr()
    assert main(["fit", str(recipe), f"paths.runs={cut}"]) == 143
    err = capsys.readouterr().err
    (run_dir,) = run_dirs(cut, "tiny")
    checkpoint = run_dir / "checkpoints" / "last.ckpt"
    assert_interrupt_message(err, "SIGTERM", recipe, checkpoint)
    assert "(1 of 2 epochs done)" in err
    assert torch.load(checkpoint, map_location="cpu", weights_only=False)["epoch"] == 0
    assert not list((cut / "artifacts" / "pose").iterdir())  # nothing half-written

    with_callback(None)
    assert main(["fit", str(recipe), f"paths.runs={cut}", "--resume"]) == 0
    assert f"[pose] resuming from {checkpoint}" in "".join(capsys.readouterr().err.split("\n"))
    assert run_dirs(cut, "tiny") == [run_dir]  # the interrupted run directory was continued
    assert (run_dir / "metrics-part1.csv").is_file() and (run_dir / "metrics.csv").is_file()
    a, b = artifact_dir(full), artifact_dir(cut)
    assert_same_state(a / "network.pt", b / "network.pt")
    assert json.loads((a / "test_metrics.json").read_text()) == json.loads(
        (b / "test_metrics.json").read_text()
    )
    assert (a / "metrics.json").read_text() == (b / "metrics.json").read_text()
    assert a.name == b.name  # the same artifact hash


# ----------------------------------------------------------------------------- linear stage
@pytest.fixture
def linear(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Callable[..., Path]:
    """Write a recipe of the fast linear stage; ``gce fit`` in this process runs it."""
    monkeypatch.setattr(pipeline, "STAGES", dict(resume_stage.STAGES))

    def write(runs: Path, epochs: int = 3) -> Path:
        recipe = tmp_path / "linear.yaml"
        recipe.write_text(LINEAR_RECIPE.format(runs=runs, epochs=epochs))
        return recipe

    return write


def test_sigint_stops_with_code_130_and_resume_continues_the_newest_run(
    tmp_path: Path, linear, with_callback, capsys: pytest.CaptureFixture[str]
) -> None:
    full = linear(tmp_path / "full")
    assert main(["fit", str(full)]) == 0
    recipe = linear(tmp_path / "cut")
    handlers = [signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)]
    with_callback(SignalAt(signal.SIGINT, epoch=2, batch=3))
    capsys.readouterr()
    assert main(["fit", str(recipe)]) == 130
    err = capsys.readouterr().err
    (first,) = run_dirs(tmp_path / "cut", "linear")
    assert_interrupt_message(err, "SIGINT", recipe, first / "checkpoints" / "last.ckpt")
    assert "(2 of 3 epochs done)" in err
    assert [signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)] == handlers

    with_callback(SignalAt(signal.SIGINT, epoch=1, batch=0))
    assert main(["fit", str(recipe)]) == 130  # without --resume: a fresh run, with a hint
    assert f"{first} holds an unfinished run" in "".join(capsys.readouterr().err.split("\n"))
    first, second = run_dirs(tmp_path / "cut", "linear")
    with_callback(None)
    assert main(["fit", str(recipe), "--resume"]) == 0  # continues the newest one
    assert str(second / "checkpoints") in "".join(capsys.readouterr().err.split("\n"))
    weights = resume_stage.WEIGHTS_FILE
    assert_same_state(
        artifact_dir(tmp_path / "full") / weights, artifact_dir(tmp_path / "cut") / weights
    )


def test_interrupt_in_the_first_epoch_says_there_is_no_checkpoint_yet(
    tmp_path: Path, linear, with_callback, capsys: pytest.CaptureFixture[str]
) -> None:
    recipe = linear(tmp_path / "runs")
    with_callback(SignalAt(signal.SIGTERM, epoch=0, batch=1))
    assert main(["fit", str(recipe)]) == 143
    err = capsys.readouterr().err
    assert "no epoch had finished, so there is no checkpoint yet" in err
    assert "--resume` starts the stage again" in err and "Traceback" not in err
    with_callback(None)
    assert main(["fit", str(recipe), "--resume"]) == 0
    assert "no checkpoint of artifact" in capsys.readouterr().err


def test_real_sigterm_to_a_gce_fit_process_then_resume_matches(
    tmp_path: Path, linear, capsys: pytest.CaptureFixture[str]
) -> None:
    """A real `gce fit` process (the CLI with the linear stage) gets SIGTERM mid-epoch."""
    full = linear(tmp_path / "full", epochs=4)
    assert main(["fit", str(full)]) == 0
    recipe = linear(tmp_path / "cut", epochs=4)
    env = {**os.environ, "GCE_TEST_STEP_SLEEP": "0.3", "WANDB_MODE": "disabled"}
    process = subprocess.Popen(
        [sys.executable, resume_stage.__file__, "fit", str(recipe)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    stage_dir = tmp_path / "cut" / "linear" / "pose"
    deadline = time.monotonic() + 600  # a loaded CI machine
    while not list(stage_dir.glob("*/checkpoints/last.ckpt")):
        assert process.poll() is None, process.communicate()
        assert time.monotonic() < deadline, "no checkpoint within 600 s"
        time.sleep(0.05)
    process.send_signal(signal.SIGTERM)  # 6 steps of 0.3 s per epoch: lands mid-run
    _, err = process.communicate(timeout=60)
    assert process.returncode == 143, err
    (run_dir,) = run_dirs(tmp_path / "cut", "linear")
    assert_interrupt_message(err, "SIGTERM", recipe, run_dir / "checkpoints" / "last.ckpt")
    store = tmp_path / "cut" / "artifacts" / "pose"
    assert list(store.iterdir()) == []  # neither an artifact nor a temporary directory

    assert main(["fit", str(recipe), "--resume"]) == 0
    weights = resume_stage.WEIGHTS_FILE
    assert_same_state(
        artifact_dir(tmp_path / "full") / weights, artifact_dir(tmp_path / "cut") / weights
    )
    full_record = json.loads((artifact_dir(tmp_path / "full") / "artifact.json").read_text())
    cut_record = json.loads((artifact_dir(tmp_path / "cut") / "artifact.json").read_text())
    assert full_record["loss"] == cut_record["loss"]


def _fit_and_die(recipe: Path) -> None:
    pipeline.STAGES = {"pose": "resume_stage:KilledMidWrite"}
    main(["fit", str(recipe)])


def test_stage_killed_mid_write_leaves_nothing_the_next_run_reuses(tmp_path: Path, linear) -> None:
    """SIGKILL (no clean-up runs) while the artifact is half written."""
    recipe = linear(tmp_path / "runs", epochs=1)
    child = multiprocessing.get_context("fork").Process(target=_fit_and_die, args=(recipe,))
    child.start()
    child.join(60)
    assert child.exitcode == -signal.SIGKILL
    store = tmp_path / "runs" / "artifacts" / "pose"
    lock, stale = sorted(store.iterdir())  # the dead process's artifact lock stays behind
    assert lock.name.startswith(".lock-")
    assert stale.name.startswith(".tmp-") and (stale / resume_stage.WEIGHTS_FILE).is_file()

    assert main(["fit", str(recipe)]) == 0  # retrains: the half-written directory is not reused
    (artifact,) = list(store.iterdir())  # the stale one is gone, the dead holder's lock too
    assert not artifact.name.startswith(".")
    state = torch.load(artifact / resume_stage.WEIGHTS_FILE, weights_only=True)
    assert set(state) == {"layer.weight", "layer.bias"}
