"""Stage-2 task: the paper's loss, frozen c and V, the instance-table checks, learning."""

from __future__ import annotations

import pytest
import torch

from gce.config.stage_configs import ShapeStage2Config
from gce.errors import DataError
from gce.geometry.chamfer import chamfer_distance
from gce.tasks.shape_stage2 import ShapeStage2Task, centred_points
from helpers.synthetic_shapes import partial_clouds, synthetic_stage1, tiny_regressor


def _task(**overrides: object) -> ShapeStage2Task:
    torch.manual_seed(0)
    artifact = synthetic_stage1()
    targets = artifact.reconstruct_instances() * 1.05  # complete clouds, stage-1 frame
    return ShapeStage2Task(
        ShapeStage2Config(**overrides), tiny_regressor(artifact), artifact, targets
    )


def _batch(task: ShapeStage2Task, rows: list[int], offset: float = 0.5) -> dict:
    points = partial_clouds(len(rows)) + offset  # camera-frame cloud away from the origin
    return {
        "points": points,
        "center": points.mean(dim=1),
        "category": task.table_category[rows].clone(),
        "instance_id": torch.tensor(rows),
        "model_id": [task.model_ids[r] for r in rows],
    }


def test_defaults_are_the_paper_recipe() -> None:
    config = ShapeStage2Config()
    assert (config.lambda_cd, config.lambda_para) == (1.0, 0.1)
    assert (config.lambda_code, config.lambda_scale) == (1.0, 0.1)
    assert (config.lr, config.epochs) == (1e-3, 30)
    assert (config.augment_p, config.augment_rotation_deg) == (0.5, 20.0)
    assert config.encoder == {"name": "pointnet2_msg"} and not config.shared_encoder


@pytest.mark.parametrize("reduction", ["mean", "sum"])
def test_loss_is_cd_plus_weighted_l1_to_the_stage1_codes(reduction: str) -> None:
    task = _task(l1_reduction=reduction)
    batch = _batch(task, [0, 1, 2, 3])
    out = task.losses(batch)
    # untrained: a = 0, s = 1, so U = c and the L1 terms are |ā| and |1 - s̄|
    index = batch["instance_id"]
    prototype = task.prototypes[batch["category"]]
    cd = chamfer_distance(prototype, task.targets[index], reduction="none")
    reduce = torch.mean if reduction == "mean" else torch.sum
    code = reduce(task.table_codes[index].abs(), dim=-1).mean()
    scale = reduce((1 - task.table_scale[index]).abs(), dim=-1).mean()
    expected = cd.mean() + 0.1 * (1.0 * code + 0.1 * scale)
    assert torch.allclose(out["chamfer"], cd, atol=1e-6)
    assert torch.allclose(out["loss"], expected, atol=1e-6)


def test_input_is_centred_on_the_batch_center() -> None:
    task = _task()
    batch = _batch(task, [0, 1])
    assert torch.allclose(centred_points(batch).mean(dim=1), torch.zeros(2, 3), atol=1e-6)


def test_training_lowers_the_loss_and_leaves_c_and_v_frozen() -> None:
    task = _task(lr=3e-3)
    prototypes, basis = task.prototypes.clone(), task.basis.clone()
    names = {name for name, _ in task.named_parameters()}
    assert not any("prototypes" in n or "basis" in n for n in names)
    optimiser = task.configure_optimizers()
    batch = _batch(task, [0, 1, 2, 3])
    first = task.losses(batch)["loss"].item()
    for _ in range(25):
        optimiser.zero_grad()
        task.losses(batch)["loss"].backward()
        optimiser.step()
    assert task.losses(batch)["loss"].item() < 0.8 * first
    assert torch.equal(task.prototypes, prototypes) and torch.equal(task.basis, basis)


def test_samples_outside_the_code_table_or_of_another_category_fail_clearly() -> None:
    task = _task()
    batch = _batch(task, [0, 1])
    batch["instance_id"] = torch.tensor([0, -1])
    with pytest.raises(DataError, match="outside the stage-1 code table"):
        task.losses(batch)
    batch = _batch(task, [0, 1])
    batch["category"] = torch.tensor([1, 0])
    with pytest.raises(DataError, match="category differs"):
        task.losses(batch)


def test_targets_must_cover_the_code_table() -> None:
    artifact = synthetic_stage1()
    with pytest.raises(DataError, match="code-table rows"):
        ShapeStage2Task(
            ShapeStage2Config(), tiny_regressor(artifact), artifact, torch.zeros(1, 8, 3)
        )
