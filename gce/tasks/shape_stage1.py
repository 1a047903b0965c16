"""Stage 1 of Semantic Shape Reconstruction: fit the deep linear shape model of every category.

Paper §3.2 (eqs. 4-5) and appendix ("Training process details", item 1): the model
``U = s ⊙ (c + Σ a_i v_i)`` of each category is fitted to complete clouds sampled from the
training CAD models by minimising the squared two-way mean chamfer distance, with the
curriculum prototype → scale → basis vectors one at a time (:mod:`gce.models.shape_curriculum`),
Adam at 1e-3 for 1000 epochs (the recipe value; demo recipes use fewer).

Per-instance codes (a, s) are learnable embeddings (an auto-decoder,
docs/reference-behaviour.md#per-instance-codes), so each instance's codes are its optimal codes ā,
s̄ when training ends. The
exported artifact (:mod:`gce.ssr.stage1_artifact`) stores them in the option-A table with each
instance's chamfer, after the exact gauge-fixing reparametrisations of
docs/reference-behaviour.md#per-instance-codes.

Batch contract (``gce.data.datamodules.ShapeDataModule``, stage 1): ``points (B, M, 3)``
float complete canonical clouds (NOCS frame by default: centred on the box, divided by the
box diagonal, anisotropy kept), ``category (B,)`` int64 and ``instance_id (B,)`` int64, the
row of the instance in the training table given at construction.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Iterator, Sequence
from typing import Any, cast

import lightning.pytorch as pl
import torch
from lightning.pytorch.utilities import rank_zero_info
from torch import Tensor

from gce.config.stage_configs import ShapeStage1Config as Config
from gce.errors import DataError
from gce.geometry.chamfer import chamfer_distance
from gce.models.shape_curriculum import PlateauCurriculum, phase_names, phase_state
from gce.models.shape_init import init_prototype
from gce.models.shape_model import (
    DeepLinearShapeModel,
    InstanceCodes,
    fold_mean_code,
    fold_mean_scale,
    normalise_basis,
)
from gce.ssr.stage1_artifact import InstanceCode, Stage1Artifact
from gce.tasks.numerics import check_training_loss

__all__ = ["Config", "ShapeStage1Task"]


class ShapeStage1Task(pl.LightningModule):
    """Fit one deep linear shape model per category to complete training clouds (stage 1).

    Args:
        config: The stage config.
        instances: The training table: ``(model_id, category)`` per row; a batch's
            ``instance_id`` indexes it.
        category_names: Name of each category id (the dataset's class list). A category
            without training instances gets no model: it is not trained, scheduled or reported
            (:attr:`trained_categories`).
        frame: Frame of the clouds: ``nocs`` (already size-normalised) or ``metric`` (the
            reported chamfer is then computed after dividing both clouds by the GT cloud's
            bounding-box diagonal).

    Raises:
        DataError: An instance with an unknown category, or no instance at all.
    """

    def __init__(
        self,
        config: Config,
        instances: Sequence[tuple[str, int]],
        category_names: Sequence[str],
        frame: str = "nocs",
    ) -> None:
        super().__init__()
        if frame not in ("nocs", "metric"):
            raise ValueError(f"frame must be 'nocs' or 'metric', got {frame!r}")
        self.config, self.frame = config, frame
        self.instances = [(str(model_id), int(category)) for model_id, category in instances]
        self.category_names = [str(name) for name in category_names]
        k = len(self.category_names)
        counts = [0] * k
        for model_id, category in self.instances:
            if not 0 <= category < k:
                raise DataError(
                    f"training instance {model_id!r} has category {category}, outside the "
                    f"{k} categories {self.category_names}."
                )
            counts[category] += 1
        if not self.instances:
            raise DataError(
                "stage 1 got an empty training instance table; the dataset's training scenes "
                "name no CAD model. Check the data root and `gce data check`."
            )
        self.trained_categories = [c for c in range(k) if counts[c]]
        self.model = DeepLinearShapeModel(
            k,
            config.num_points,
            config.num_basis,
            basis=config.basis,
            scale_parametrisation=config.scale_parametrisation,
            parametric_hidden=tuple(config.parametric_hidden),
        )
        self.codes = InstanceCodes(
            len(self.instances), config.num_basis, config.code_init_std, config.seed
        )
        self.initialised: Tensor
        self.register_buffer("initialised", torch.tensor(False))
        self.instance_chamfer: Tensor
        self.register_buffer("instance_chamfer", torch.full((len(self.instances),), float("nan")))
        phases = phase_names(config.num_basis, config.scale_phase)
        self.curricula = [
            PlateauCurriculum(
                phases,
                config.plateau_tolerance,
                config.plateau_patience,
                config.phase_max_epochs,
                config.phase_min_epochs,
            )
            for _ in range(k)
        ]
        # epoch sums (category chamfer sum / count, instance NOCS chamfer sum / count), reduced
        # over processes at the end of each epoch
        self._accumulators = [
            torch.zeros(size, dtype=torch.float64)
            for size in (k, k, len(instances), len(instances))
        ]
        self._last_epoch = -1
        self._apply_phases()

    # --- set-up -----------------------------------------------------------------------------
    def _apply_phases(self) -> None:
        for category, curriculum in enumerate(self.curricula):
            scale, active = phase_state(curriculum.phase, self.config.scale_phase)
            self.model.set_phase(category, scale, active)

    def initialise_prototypes(self, batches: Iterable[dict[str, Any]]) -> None:
        """Initialise every prototype from one pass over training batches.

        The first cloud seen of each instance enters the configured method.

        Raises:
            DataError: A category has no cloud in ``batches``.
        """
        clouds: dict[int, dict[int, Tensor]] = {k: {} for k in self.trained_categories}
        for batch in batches:
            if "points" not in batch:  # every sample of the batch was skipped
                continue
            for points, category, index in zip(
                batch["points"],
                batch["category"].tolist(),
                batch["instance_id"].tolist(),
                strict=True,
            ):
                clouds[category].setdefault(index, points.detach().cpu().float())
        with torch.no_grad():
            for category, by_instance in clouds.items():
                if not by_instance:
                    raise DataError(
                        f"no training cloud of category {self.category_names[category]!r} "
                        "reached stage 1's prototype initialisation; check the data split."
                    )
                ordered = [by_instance[i] for i in sorted(by_instance)]
                prototype = init_prototype(
                    ordered,
                    self.config.num_points,
                    self.config.prototype_init,
                    seed=self.config.seed + category,
                    kmeans_iterations=self.config.kmeans_iterations,
                )
                self.model.prototypes[category] = prototype.to(self.model.prototypes)
        self.initialised.fill_(True)

    def on_train_start(self) -> None:
        """Initialise the prototypes from the training data unless already done (or resumed)."""
        untrained = [
            name for k, name in enumerate(self.category_names) if k not in self.trained_categories
        ]
        if untrained:
            rank_zero_info(f"shape_stage1: no training instances, no model for: {untrained}")
        if not bool(self.initialised):
            self.initialise_prototypes(_dataset_batches(self.trainer.train_dataloader))

    def configure_optimizers(self) -> torch.optim.Optimizer:
        """Adam over the shape models and the code table (paper: lr 1e-3)."""
        code_lr = self.config.code_lr if self.config.code_lr is not None else self.config.lr
        return torch.optim.Adam(
            [
                {"params": list(self.model.parameters()), "lr": self.config.lr},
                {"params": list(self.codes.parameters()), "lr": code_lr},
            ]
        )

    # --- training ----------------------------------------------------------------------------
    def reconstruct(self, category: Tensor, instance_id: Tensor) -> Tensor:
        """The current reconstruction ``(B, I, 3)`` of training instances."""
        codes, raw_scale = self.codes(instance_id)
        return self.model(category, codes, self.model.scale(raw_scale))

    def _nocs_chamfer(self, chamfer: Tensor, points: Tensor) -> Tensor:
        if self.frame == "nocs":
            return chamfer
        diagonal = (points.amax(1) - points.amin(1)).norm(dim=-1)
        return chamfer / diagonal.pow(2).clamp_min(1e-12)

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor | None:
        """Chamfer loss of the batch's reconstructions (paper eq. 5, one prototype per class).

        A batch whose samples were all skipped (``skip_bad``) is skipped (returns ``None``).
        """
        if "points" not in batch:
            return None
        points = batch["points"].to(self.model.prototypes.dtype)
        category, index = batch["category"], batch["instance_id"]
        codes, raw_scale = self.codes(index)
        reconstruction = self.model(category, codes, self.model.scale(raw_scale))
        chamfer = chamfer_distance(reconstruction, points, reduction="none")
        terms = {"chamfer": chamfer.mean()}
        if self.config.code_regularisation > 0:
            active = torch.arange(self.config.num_basis, device=codes.device)
            mask = (active < self.model.active_basis[category].unsqueeze(1)).to(codes.dtype)
            terms["code_l2"] = self.config.code_regularisation * (codes * mask).pow(2).mean()
        check_training_loss(self, terms, batch_idx)
        loss = cast(Tensor, sum(terms.values()))
        detached = chamfer.detach().double()
        ones = torch.ones_like(detached)
        self._accumulators = [t.to(detached.device) for t in self._accumulators]
        category_sum, category_count, instance_sum, instance_count = self._accumulators
        category_sum.index_add_(0, category, detached)
        category_count.index_add_(0, category, ones)
        instance_sum.index_add_(0, index, self._nocs_chamfer(detached, points.detach().double()))
        instance_count.index_add_(0, index, ones)
        self.log("train/loss", loss, on_step=False, on_epoch=True, batch_size=len(points))
        return loss

    def on_train_epoch_end(self) -> None:
        """Log per-category chamfer and advance each category's curriculum."""
        sums, counts, instance_sum, instance_count = (
            self.trainer.strategy.reduce(t, reduce_op="sum") for t in self._accumulators
        )
        seen = instance_count > 0
        self.instance_chamfer[seen] = (instance_sum[seen] / instance_count[seen]).to(
            self.instance_chamfer
        )
        epoch = self.current_epoch
        for category, curriculum in enumerate(self.curricula):
            if counts[category] <= 0:
                continue
            name = self.category_names[category]
            mean = float(sums[category] / counts[category])
            self.log(f"train/chamfer/{name}", mean, sync_dist=False)
            new_phase = curriculum.update(epoch, mean)
            if new_phase is not None:
                scale, active = phase_state(new_phase, self.config.scale_phase)
                self.model.set_phase(category, scale, active)
                reason = curriculum.history[-2].reason
                rank_zero_info(
                    f"shape_stage1: {name}: epoch {epoch}: {reason} -> phase {new_phase} "
                    f"(loss {mean:.6g})"
                )
            self.log(f"curriculum/{name}", float(curriculum.index), sync_dist=False)
        for accumulator in self._accumulators:
            accumulator.zero_()
        self._last_epoch = epoch

    def on_train_end(self) -> None:
        """Close the running phase of every curriculum."""
        for curriculum in self.curricula:
            curriculum.close(self._last_epoch)

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Keep the curriculum state in checkpoints."""
        checkpoint["shape_curricula"] = [c.state_dict() for c in self.curricula]

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Restore the curriculum state."""
        for curriculum, state in zip(self.curricula, checkpoint["shape_curricula"], strict=True):
            curriculum.load_state_dict(state)

    # --- results -----------------------------------------------------------------------------
    def schedule(self) -> dict[str, list[dict[str, Any]]]:
        """Per trained category name, the curriculum's phase records so far."""
        return {
            self.category_names[k]: [dataclasses.asdict(r) for r in self.curricula[k].history]
            for k in self.trained_categories
        }

    @torch.no_grad()
    def measure(self, batches: Iterable[dict[str, Any]]) -> Tensor:
        """Recompute each instance's NOCS-space chamfer with the current codes.

        Returns:
            ``(J,)`` the updated ``instance_chamfer`` (instances absent from ``batches`` keep
            their last training value).
        """
        for batch in batches:
            if "points" not in batch:
                continue
            points = batch["points"].to(self.device, self.model.prototypes.dtype)
            category = batch["category"].to(self.device)
            index = batch["instance_id"].to(self.device)
            chamfer = chamfer_distance(self.reconstruct(category, index), points, reduction="none")
            self.instance_chamfer[index] = self._nocs_chamfer(chamfer, points)
        return self.instance_chamfer

    @torch.no_grad()
    def to_artifact(self) -> Stage1Artifact:
        """The stage-1 artifact: c, V and the code table, gauge-fixed as configured.

        Codes are exported as they act now: an inactive basis vector's code is 0 and an
        inactive scale is 1, so the all-active model of the artifact reproduces every
        reconstruction exactly.

        Raises:
            DataError: An instance was never trained on (its chamfer is unknown).
        """
        chamfers = self.instance_chamfer.tolist()
        unseen = [m for (m, _), c in zip(self.instances, chamfers, strict=True) if math.isnan(c)]
        if unseen:
            raise DataError(
                f"stage 1 never saw training instances {unseen[:5]} (of {len(unseen)}); "
                "their clouds did not load. Check `gce data check` or the skip_bad setting."
            )
        model = self.model
        categories = torch.tensor([c for _, c in self.instances], device=model.prototypes.device)
        active = torch.arange(model.num_basis, device=categories.device) < model.active_basis[
            categories
        ].unsqueeze(1)
        codes = self.codes.codes * active.to(self.codes.codes.dtype)
        scale = model.scale(self.codes.raw_scale)
        scale = torch.where(
            model.scale_active[categories].unsqueeze(1), scale, torch.ones_like(scale)
        )
        prototypes = model.prototypes.detach().clone()
        basis = model.basis().detach().clone()
        codes = codes.detach().clone()
        for category in range(model.num_categories):
            rows = (categories == category).nonzero().squeeze(1)
            if self.config.fold_mean_scale:
                prototypes[category], basis[category], scale[rows] = fold_mean_scale(
                    prototypes[category], basis[category], scale[rows]
                )
            if self.config.basis_normalisation == "unit_rms":
                basis[category], codes[rows] = normalise_basis(basis[category], codes[rows])
            if self.config.fold_mean_code:
                prototypes[category], codes[rows] = fold_mean_code(
                    prototypes[category], basis[category], codes[rows]
                )
        instances = [
            InstanceCode(
                model_id=model_id,
                category=category,
                codes=[float(v) for v in codes[row].tolist()],
                scale=[float(v) for v in scale[row].tolist()],
                chamfer=float(self.instance_chamfer[row]),
            )
            for row, (model_id, category) in enumerate(self.instances)
        ]
        return Stage1Artifact(
            category_names=list(self.category_names),
            prototypes=prototypes.cpu().float(),
            basis=basis.cpu().float(),
            instances=instances,
            scale_parametrisation=self.config.scale_parametrisation,
            frame=self.frame,
            basis_kind=self.config.basis,
            basis_convention=self.config.basis_normalisation,
            mean_code_folded=self.config.fold_mean_code,
            mean_scale_folded=self.config.fold_mean_scale,
            schedule=self.schedule(),
            config=_jsonable(dataclasses.asdict(self.config)),
        )


def _dataset_batches(loader: Any, size: int = 64) -> Iterator[dict[str, Any]]:
    """Every item of a loader's dataset once, collated in order, without its sampler.

    The prototype initialisation reads the dataset directly: iterating the Trainer's own
    train loader inside ``on_train_start`` consumes the first epoch's batches.
    """
    dataset, collate = loader.dataset, loader.collate_fn
    for start in range(0, len(dataset), size):
        yield collate([dataset[i] for i in range(start, min(start + size, len(dataset)))])


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {key: _jsonable(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(item) for item in value]
    return value
