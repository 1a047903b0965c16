"""Numerical failure (docs/robustness.md): a non-finite loss stops training with one paragraph
naming
the step and the loss term, exit code 2 and no traceback — in the pose stage and the shape
stages."""

from __future__ import annotations

from pathlib import Path

import lightning.pytorch as pl
import pytest
import torch

from gce.cli import main
from gce.config.stage_configs import ShapeStage2Config
from gce.errors import NonFiniteLossError
from gce.models.losses import PoseLoss
from gce.tasks.numerics import check_training_loss
from gce.tasks.shape_stage2 import ShapeStage2Task
from helpers.synthetic_shapes import partial_clouds, synthetic_stage1, tiny_regressor
from helpers.tiny_recipes import TINY_POSE


def test_pose_fit_stops_at_the_first_nan_term_naming_step_and_term(
    tmp_path: Path,
    synthcat_root: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    calls = {"n": 0}
    forward = PoseLoss.forward

    def nan_at_first_step(self, prediction, target):
        terms = forward(self, prediction, target)
        calls["n"] += 1
        if calls["n"] == 1:
            terms["rec"] = terms["rec"] * float("nan")
        return terms

    monkeypatch.setattr(PoseLoss, "forward", nan_at_first_step)
    recipe = tmp_path / "tiny.yaml"
    recipe.write_text(TINY_POSE.format(runs=tmp_path / "runs", root=synthcat_root))
    assert main(["fit", str(recipe)]) == 2
    err = capsys.readouterr().err
    message = " ".join(err[err.index("error: ") :].split())
    assert "PoseTask: training stopped at global step 0 (epoch 0, batch 0)" in message
    assert "non-finite loss term(s) rec=nan" in message and "Lower the learning rate" in message
    assert "Traceback" not in err
    assert not list((tmp_path / "runs" / "artifacts" / "pose").iterdir())


def test_shape_stage2_step_names_the_bad_term() -> None:
    torch.manual_seed(0)
    artifact = synthetic_stage1()
    task = ShapeStage2Task(
        ShapeStage2Config(),
        tiny_regressor(artifact),
        artifact,
        artifact.reconstruct_instances(),
    )
    rows = [0, 1]
    points = partial_clouds(len(rows)) + 0.5
    points[0, :3] = float("inf")
    batch = {
        "points": points,
        "center": points.mean(dim=1),
        "category": task.table_category[rows].clone(),
        "instance_id": torch.tensor(rows),
        "model_id": [task.model_ids[r] for r in rows],
    }
    with pytest.raises(NonFiniteLossError, match=r"ShapeStage2Task: .* global step 0 .*chamfer="):
        task.training_step(batch, 0)


class _Step(pl.LightningModule):
    global_step = 7  # type: ignore[assignment]
    current_epoch = 2  # type: ignore[assignment]


def test_check_names_every_bad_term_and_summarises_tensors() -> None:
    terms = {
        "ocd": torch.tensor(0.5),
        "nocs": torch.tensor(float("inf")),
        "chamfer": torch.tensor([1.0, float("nan"), float("nan")]),
    }
    with pytest.raises(NonFiniteLossError) as error:
        check_training_loss(_Step(), terms, 3)
    message = str(error.value)
    assert "_Step: training stopped at global step 7 (epoch 2, batch 3)" in message
    assert "nocs=inf, chamfer=2 of 3 values non-finite" in message and "ocd" not in message
    check_training_loss(_Step(), {"ocd": torch.tensor(0.5)}, 0)  # finite: no error
