"""Stage 2 of Semantic Shape Reconstruction: regress shape codes from partial clouds.

Paper §3.2 (eqs. 6-7) and appendix ("Training process details", item 2): with stage 1's c^k
and V^k frozen, the regressor (:class:`~gce.models.shape_regressor.ShapeRegressor`) maps the
observed partial cloud to (a, s) and is trained with

    L = λ_CD · CD(U, X) + λ_para · (λ1 · |a − ā| + λ2 · |s − s̄|),   U = s ⊙ (c + Σ a_d v_d),

λ_CD = 1, λ_para = 0.1, λ1 = 1, λ2 = 0.1, Adam 1e-3 for 30 epochs, where (ā, s̄) are the
instance's stage-1 codes and X its complete cloud in the stage-1 frame.

Batch contract (``ShapeDataModule`` stage 2, see :mod:`gce.data.sample`): ``points (B, N, 3)``
observed points (after the stage-2 augmentation: rotations ≤ 20° with p 0.5 about the
centroid), ``center (B, 3)`` their centroid, ``category (B,)`` and ``instance_id (B,)`` (the
row of the stage-1 code table). The input is ``points − center``: centred, metres, camera
orientation.

**CD target.** X is the instance's complete cloud exactly as stage 1 saw it: the reader's
fixed FPS cloud of the CAD model, divided by the model's box diagonal ``‖model_size‖`` in the
``nocs`` frame (:class:`gce.data.datasets.ShapeCloudDataset`). It is the batch's
``model_points`` (= that cloud × ``model_scale``, metres) put back into the stage-1 frame;
taking it from the reader by instance row avoids recovering ``model_scale`` and the stored
model size from the batch (``‖size‖`` of the labels equals ``model_scale·‖model_size‖`` on
SynthCat and NOCS, not necessarily on HouseCat6D).
"""

from __future__ import annotations

from typing import Any

import lightning.pytorch as pl
import torch
from torch import Tensor

from gce.config.stage_configs import ShapeStage2Config as Config
from gce.errors import DataError
from gce.geometry.chamfer import chamfer_distance
from gce.models.shape_regressor import ShapeRegressor
from gce.ssr.stage1_artifact import Stage1Artifact
from gce.tasks.numerics import check_training_loss

__all__ = ["Config", "ShapeStage2Task", "centred_points"]


def centred_points(batch: dict[str, Any]) -> Tensor:
    """The regressor's input: ``points − center`` (the centroid of the un-augmented cloud)."""
    points = batch["points"]
    center = batch["center"] if "center" in batch else points.mean(dim=1)
    return points - center[:, None, :]


class ShapeStage2Task(pl.LightningModule):
    """Train the shape-code regressor against frozen stage-1 models.

    Args:
        config: The stage config.
        regressor: The regressor to train.
        stage1: The stage-1 artifact (c, V and the code table, training-table order).
        targets: ``(J, M, 3)`` complete cloud of every code-table row, stage-1 frame.

    Raises:
        DataError: ``targets`` does not match the code table.
    """

    def __init__(
        self,
        config: Config,
        regressor: ShapeRegressor,
        stage1: Stage1Artifact,
        targets: Tensor,
    ) -> None:
        super().__init__()
        if targets.ndim != 3 or targets.shape[0] != len(stage1.instances):
            raise DataError(
                f"stage 2 got {tuple(targets.shape)} target clouds for "
                f"{len(stage1.instances)} code-table rows; expected (J, M, 3)."
            )
        self.config, self.regressor = config, regressor
        self.model_ids = [item.model_id for item in stage1.instances]
        category, codes, scale, _ = stage1.code_table()
        self.prototypes: Tensor
        self.register_buffer("prototypes", stage1.prototypes.float().clone())
        self.basis: Tensor
        self.register_buffer("basis", stage1.basis.float().clone())
        self.table_category: Tensor
        self.register_buffer("table_category", category)
        self.table_codes: Tensor
        self.register_buffer("table_codes", codes)
        self.table_scale: Tensor
        self.register_buffer("table_scale", scale)
        self.targets: Tensor
        self.register_buffer("targets", targets.float())

    def decode(self, category: Tensor, codes: Tensor, scale: Tensor) -> Tensor:
        """``U = s ⊙ (c + Σ a_d V[d])`` with the frozen c, V: ``(B, I, 3)``."""
        points = self.prototypes[category] + torch.einsum(
            "bd,bdic->bic", codes, self.basis[category]
        )
        return points * scale.unsqueeze(1)

    def _rows(self, batch: dict[str, Any]) -> tuple[Tensor, Tensor]:
        index, category = batch["instance_id"], batch["category"]
        if bool((index < 0).any()) or bool((index >= len(self.model_ids)).any()):
            bad = [m for m, i in zip(batch["model_id"], index.tolist(), strict=True) if i < 0]
            raise DataError(
                f"stage 2 got training samples of instances outside the stage-1 code table "
                f"({bad[:5]}); the training split and the stage-1 artifact disagree. Rerun "
                "stage 1 on this data (`gce fit RECIPE --stage shape_stage1 --force`)."
            )
        if bool((self.table_category[index] != category).any()):
            raise DataError(
                "stage 2: a sample's category differs from its stage-1 code-table row; the "
                "stage-1 artifact was trained on other data. Rerun stage 1."
            )
        return index, category

    def losses(self, batch: dict[str, Any]) -> dict[str, Tensor]:
        """``loss``, ``chamfer`` (B,), ``code_l1`` and ``scale_l1`` of a batch."""
        index, category = self._rows(batch)
        codes, scale = self.regressor(centred_points(batch).to(self.prototypes), category)
        reconstruction = self.decode(category, codes, scale)
        chamfer = chamfer_distance(reconstruction, self.targets[index], reduction="none")
        reduce = torch.mean if self.config.l1_reduction == "mean" else torch.sum
        code_l1 = reduce((codes - self.table_codes[index]).abs(), dim=-1).mean()
        scale_l1 = reduce((scale - self.table_scale[index]).abs(), dim=-1).mean()
        cfg = self.config
        para = cfg.lambda_code * code_l1 + cfg.lambda_scale * scale_l1
        loss = cfg.lambda_cd * chamfer.mean() + cfg.lambda_para * para
        return {"loss": loss, "chamfer": chamfer, "code_l1": code_l1, "scale_l1": scale_l1}

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor | None:
        """Eq. 7 on one batch (a batch whose samples were all skipped is skipped)."""
        if "points" not in batch:
            return None
        out = self.losses(batch)
        check_training_loss(self, out, batch_idx)
        size = len(batch["points"])
        self.log("train/loss", out["loss"], on_step=False, on_epoch=True, batch_size=size)
        self.log("train/chamfer", out["chamfer"].mean(), on_epoch=True, batch_size=size)
        self.log("train/code_l1", out["code_l1"], on_epoch=True, batch_size=size)
        self.log("train/scale_l1", out["scale_l1"], on_epoch=True, batch_size=size)
        return out["loss"]

    def configure_optimizers(self) -> torch.optim.Optimizer:
        """Adam over the regressor (paper: lr 1e-3); c and V are buffers, frozen."""
        return torch.optim.Adam(self.regressor.parameters(), lr=self.config.lr)
