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
from gce.errors import UserError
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


# ----------------------------------------------------------------------------- output folders
EXAMPLE_RESULTS = Path(__file__).parents[2] / "examples" / "results" / "housecat6d"
RECIPES = Path(__file__).parents[2] / "recipes"


@pytest.fixture
def store_artifact(tmp_path: Path) -> Path:
    """A stored pose artifact (record, weights and manifest) under ``runs/artifacts``."""
    from gce.pipeline import manifest

    artifact = tmp_path / "runs" / "artifacts" / "pose" / "0123456789abcdef"
    artifact.mkdir(parents=True)
    (artifact / "artifact.json").write_text('{"stage": "pose", "hash": "0123456789abcdef"}')
    (artifact / "network.pt").write_bytes(b"weights")
    manifest.write(artifact)
    return artifact


@pytest.mark.parametrize(
    "argv",
    [
        pytest.param(["export", "{art}", "--out", "{art}/network.pt", "--force"], id="export"),
        pytest.param(
            [
                "import-agpose",
                "x.pt",
                "--dataset",
                "housecat6d",
                "--out",
                "{art}/network.pt",
                "--force",
            ],
            id="import-agpose",
        ),
        pytest.param(
            [
                "evaluate",
                str(EXAMPLE_RESULTS),
                "--protocol",
                "housecat6d",
                "--out",
                "{art}",
                "--force",
            ],
            id="evaluate",
        ),
        pytest.param(["compare", "{art}", "--out", "{art}/../compare"], id="compare"),
        pytest.param(["config", str(RECIPES / "synthcat.yaml"), "--out", "{art}/.."], id="config"),
        pytest.param(["data", "show", "x", "--out", "{art}/../../show.png"], id="data show"),
    ],
)
def test_no_verb_writes_inside_the_artifact_store(
    store_artifact: Path, argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    """Even with --force: only the stage writers of `gce fit` write in runs/artifacts/."""
    before = {p: p.read_bytes() for p in store_artifact.iterdir()}
    argv = [a.replace("{art}", str(store_artifact)) for a in argv]
    assert main(argv) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "inside the artifact store" in err and "only `gce fit` writes" in err
    assert {p: p.read_bytes() for p in store_artifact.iterdir()} == before
    assert sorted(p.name for p in store_artifact.parent.parent.iterdir()) == ["pose"]


def test_an_existing_file_is_replaced_only_with_force(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    mine = tmp_path / "model.pt"
    mine.write_bytes(b"my own model")
    assert main(["import-agpose", "missing.pt", "--dataset", "housecat6d", "--out", str(mine)]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert f"--out {mine} exists" in err and "pass --force to replace it" in err
    assert mine.read_bytes() == b"my own model"


def test_evaluate_rewrites_its_own_folder_and_refuses_a_foreign_one(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`make example-eval` twice works; a folder of the user's files needs --force."""
    out = tmp_path / "eval"
    command = ["evaluate", str(EXAMPLE_RESULTS), "--protocol", "housecat6d", "--iou", "legacy"]
    assert main([*command, "--out", str(out)]) == 0
    first = (out / "metrics.json").read_text()
    assert main([*command, "--out", str(out)]) == 0  # its own earlier output: rewritten
    assert (out / "metrics.json").read_text() == first

    mine = tmp_path / "notes"
    mine.mkdir()
    (mine / "metrics.json").write_text("my numbers")
    capsys.readouterr()
    assert main([*command, "--out", str(mine)]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "already holds 1 file(s)" in err and "--force" in err
    assert (mine / "metrics.json").read_text() == "my numbers"
    assert main([*command, "--out", str(mine), "--force"]) == 0
    assert (mine / "metrics.json").read_text() == first


def test_rewriting_an_output_folder_removes_the_earlier_outputs_and_keeps_the_rest(
    tmp_path: Path,
) -> None:
    """A verb's second run into its folder starts fresh: no stale file of the first run."""
    from gce.commands.outputs import output_folder

    folder = tmp_path / "out"
    folder.mkdir()
    (folder / "readme.txt").write_text("the user's")
    with output_folder(folder, "predict", force=True) as out:
        (out / "a").mkdir()
        (out / "a" / "poses.json").write_text("{}")
        (out / "b.json").write_text("{}")
    with output_folder(folder, "predict") as out:
        assert sorted(p.name for p in out.iterdir()) == [".gce-output.json", "readme.txt"]
        (out / "b.json").write_text("{}")
    with pytest.raises(UserError, match="gce predict"), output_folder(folder, "evaluate"):
        pass


def test_gce_test_writes_a_fresh_results_folder(
    tmp_path: Path, synthcat_root: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A second `gce test --out DIR` scores only its own images, never an older pickle."""
    from helpers.tiny_recipes import TINY_POSE

    recipe = tmp_path / "tiny.yaml"
    recipe.write_text(
        TINY_POSE.format(runs=tmp_path / "runs", root=synthcat_root).replace(
            "epochs: 2", "epochs: 1"
        )
    )
    assert main(["fit", str(recipe)]) == 0
    out = tmp_path / "test"
    assert main(["test", str(recipe), "--out", str(out)]) == 0
    first = (out / "metrics.json").read_text()
    pickles = sorted((out / "results").rglob("*.pkl"))
    assert pickles
    extra = out / "results" / "older_run.pkl"
    extra.write_bytes(pickles[0].read_bytes())  # a pickle of some earlier test
    capsys.readouterr()
    assert main(["test", str(recipe), "--out", str(out)]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "already holds result files of an earlier test" in err
    extra.unlink()
    assert main(["test", str(recipe), "--out", str(out)]) == 0
    assert (out / "metrics.json").read_text() == first
    assert sorted((out / "results").rglob("*.pkl")) == pickles
