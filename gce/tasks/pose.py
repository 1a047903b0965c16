"""The pose stage's LightningModule: GCE-Pose training, validation and test (paper §3.5, §4).

Thin glue over :class:`~gce.models.gce_pose.GCEPoseNet` and
:class:`~gce.models.losses.PoseLoss`:

- training: the batch arrives augmented (:mod:`gce.data.augment`); the network predicts in the
  augmented frame; predictions are mapped back to the camera frame before the loss, as
  AG-Pose does (docs/reference-behaviour.md#centring-and-outputs). A non-finite loss stops training
  naming the step and term.
- optimiser: Adam with a per-iteration CyclicLR ``triangular2`` schedule, 2e-5 <-> 5e-4,
  half-cycle = total steps / 6 (AG-Pose's 14,250 iterations at 150 epochs on HouseCat6D).
- validation / test: per-image result dicts in the standard format, scored by
  :class:`~gce.metrics.posemap.PoseMAP` with the dataset's protocol; test also writes one
  result pickle per image (``<scene>/<frame>.pkl``) that ``gce evaluate`` scores identically.
  Under DDP each process predicts a shard of the *instances* (the epoch sampler interleaves
  them by rank, so one frame's objects land on several processes): the per-instance
  predictions are gathered from all processes and de-duplicated by sample index before
  frames are assembled, so every process scores every frame with all its predictions and
  the table equals the single-process one. Logged training losses are averaged over processes
  (``sync_dist``), as the loss of the global batch.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from lightning.pytorch.utilities.types import OptimizerLRScheduler
from torch import Tensor

from gce.config.recipe_schema import OptimizerConfig
from gce.data.augment import pose_to_camera
from gce.errors import DataError
from gce.metrics.posemap import PoseMAP
from gce.metrics.results_io import write_result
from gce.models.gce_pose import GCEPoseNet, NetworkOutput
from gce.models.losses import PoseLoss, PosePrediction, PoseTarget
from gce.tasks.numerics import check_training_loss


def to_camera_points(points: Tensor, batch: dict[str, Any]) -> Tensor:
    """Map points of the augmented frame back to the camera frame (inverse similarity)."""
    rotation, scale = batch["aug_rotation"], batch["aug_scale"]
    translation = batch["aug_translation"]
    return (points - translation[:, None, :]) @ rotation / scale[:, None, None]


def nocs_transform(rotation: np.ndarray, translation: np.ndarray, size: np.ndarray):
    """Return the standard result-file ``RT = [‖s‖R | t]`` and ``scales = s / ‖s‖``."""
    norm = float(np.linalg.norm(size))
    transform = np.eye(4)
    transform[:3, :3] = rotation * norm
    transform[:3, 3] = translation
    return transform, size / max(norm, 1e-12)


class PoseTask(pl.LightningModule):
    """Trains and evaluates the GCE-Pose network.

    Args:
        network: The assembled network.
        loss: The loss (paper or AG-Pose variant).
        optimizer: Learning-rate schedule settings.
        protocol: Evaluation protocol name (``housecat6d`` or ``nocs``).
        iou: IoU variant of the validation metric.
        total_steps: Optimiser steps of the whole run (sets the cycle length).
        results_dir: Where ``test`` writes result pickles (None: do not write).
    """

    def __init__(
        self,
        network: GCEPoseNet,
        loss: PoseLoss,
        optimizer: OptimizerConfig,
        protocol: str,
        iou: str = "legacy",
        total_steps: int = 1,
        results_dir: Path | None = None,
    ) -> None:
        super().__init__()
        self.network = network
        self.loss = loss
        self.optimizer_config = optimizer
        self.total_steps = max(int(total_steps), 1)
        self.results_dir = results_dir
        # The records are gathered across processes before frames are assembled (see
        # _gather_records): every process then holds every frame, so the metrics do not sync.
        self.val_metric = PoseMAP(protocol=protocol, iou=iou, sync_on_compute=False)
        self.test_metric = PoseMAP(protocol=protocol, iou=iou, sync_on_compute=False)
        self._records: dict[str, list[dict[str, Any]]] = defaultdict(list)
        self.last_test_metrics: dict[str, float] = {}

    # ----------------------------------------------------------------- forward
    def predict_batch(self, batch: dict[str, Any]) -> tuple[NetworkOutput, PosePrediction]:
        """Run the network and map its outputs to the camera frame."""
        out = self.network.forward_batch(batch)
        rotation, translation, size = pose_to_camera(out.rotation, out.translation, out.size, batch)
        prediction = PosePrediction(
            keypoints=to_camera_points(out.keypoints, batch),
            keypoint_nocs=out.keypoint_nocs,
            reconstruction=to_camera_points(out.reconstruction, batch),
            rotation=rotation,
            translation=translation,
            size=size,
            reconstruction_delta=out.reconstruction_delta,
        )
        return out, prediction

    @staticmethod
    def target(batch: dict[str, Any]) -> PoseTarget:
        """The labels of a batch, camera frame; the model cloud in NOCS units."""
        size = batch["size"]
        return PoseTarget(
            points=batch.get("points_camera", batch["points"]),
            rotation=batch["rotation"],
            translation=batch["translation"],
            size=size,
            symmetric=batch.get("symmetric"),
            model=batch["model_points"] / size.norm(dim=-1)[:, None, None],
        )

    # ---------------------------------------------------------------- training
    def training_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor:
        """One optimiser step on the paper's (or AG-Pose's) loss."""
        _, prediction = self.predict_batch(batch)
        terms = self.loss(prediction, self.target(batch))
        check_training_loss(self, terms, batch_idx)
        batch_size = batch["points"].shape[0]
        self.log_dict(
            {f"train/{k}": v.detach() for k, v in terms.items()},
            batch_size=batch_size,
            on_step=True,
            on_epoch=True,
            sync_dist=True,  # the global batch's loss, not rank zero's share
        )
        self.log(
            "train/lr",
            self.trainer.optimizers[0].param_groups[0]["lr"],
            on_step=True,
            on_epoch=False,
            batch_size=batch_size,
        )
        return terms["total"]

    def configure_optimizers(self) -> OptimizerLRScheduler:
        """Adam + per-iteration CyclicLR triangular2."""
        config = self.optimizer_config
        trainable = [p for p in self.parameters() if p.requires_grad]
        optimizer = torch.optim.Adam(trainable, lr=config.base_lr, weight_decay=config.weight_decay)
        half_cycle = max(self.total_steps // (2 * config.cycles), 1)
        scheduler = torch.optim.lr_scheduler.CyclicLR(
            optimizer,
            base_lr=config.base_lr,
            max_lr=config.max_lr,
            step_size_up=half_cycle,
            mode="triangular2",
            cycle_momentum=False,
        )
        return {
            "optimizer": optimizer,
            "lr_scheduler": {"scheduler": scheduler, "interval": "step"},
        }

    # ------------------------------------------------------------- evaluation
    def _collect(self, batch: dict[str, Any], split: str) -> None:
        _, prediction = self.predict_batch(batch)
        index = batch.get("index")
        for i, key in enumerate(batch["image_key"]):
            self._records[split].append(
                {
                    "key": key,
                    "index": int(index[i]) if index is not None else None,
                    "category": int(batch["category"][i]),
                    "score": float(batch["score"][i]) if "score" in batch else 1.0,
                    "rotation": prediction.rotation[i].double().cpu().numpy(),
                    "translation": prediction.translation[i].double().cpu().numpy(),
                    "size": prediction.size[i].double().cpu().numpy(),
                }
            )

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        """Collect predictions of the validation split."""
        self._collect(batch, "val")

    def test_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        """Collect predictions of the test split."""
        self._collect(batch, "test")

    def _gather_records(self, records: list[dict[str, Any]]) -> list[dict[str, Any]]:
        """All processes' instance records, each sample once (every process gets them all).

        The epoch sampler pads the last shard by wrapping, so a sample can be predicted by two
        processes; records are kept once per sample index, in index order.
        """
        world = self.trainer.world_size if self._trainer is not None else 1
        if world <= 1 or not torch.distributed.is_initialized():
            return records
        shards: list[Any] = [None] * world
        torch.distributed.all_gather_object(shards, records)  # every process, even if empty
        if any(record["index"] is None for shard in shards for record in shard):
            raise DataError(
                "pose evaluation under DDP needs the sample index in every batch (key "
                "'index', as gce's PoseDataset writes it) to drop the samples the distributed "
                "sampler repeats; add it to the dataset's samples or evaluate on one device."
            )
        unique: dict[int, dict[str, Any]] = {}
        for shard in shards:
            for record in shard:
                unique.setdefault(record["index"], record)
        return [unique[i] for i in sorted(unique)]

    def _result_dicts(self, split: str, dataset_key: str) -> list[tuple[str, dict[str, Any]]]:
        datamodule = self.trainer.datamodule  # type: ignore[attr-defined]  # set by Trainer.fit
        dataset = datamodule.datasets[dataset_key]
        by_image: dict[str, list[dict[str, Any]]] = defaultdict(list)
        for record in self._gather_records(self._records.pop(split, [])):
            by_image[record["key"]].append(record)
        results = []
        for key in sorted(by_image):
            result = image_result(
                dataset.frame_ground_truth(key), by_image[key], dataset.frame_handle_visibility(key)
            )
            results.append((key, result))
        return results

    def on_validation_epoch_end(self) -> None:
        """Score the epoch's validation predictions with the protocol."""
        if self.trainer.sanity_checking:
            self._records.pop("val", None)
            return
        self.log_validation_images()
        results = self._result_dicts("val", "val")  # all processes' frames, on every process
        if not results:
            return
        self.val_metric.update([k for k, _ in results], [r for _, r in results])
        metrics = self.val_metric.compute()
        self.val_metric.reset()
        # Equal on every process (same frames, same predictions), so the mean over processes
        # is the value itself; every process's checkpoint callback sees the monitored value.
        self.log_dict({f"val/{k}": float(v) for k, v in metrics.items()}, sync_dist=True)

    # ------------------------------------------- validation figures (gce.viz.overlays)
    validation_image_frames: int = 2
    """Validation frames drawn at every validation epoch end (0: none)."""

    def log_validation_images(self) -> None:
        """Predicted (red) vs GT (green) boxes and keypoint NOCS errors of the first val frames.

        Rank zero only. PNGs go to ``<log dir>/images/epoch_XXXX/``; loggers with a
        ``log_image`` method (wandb) get them too. Drawing lives in :mod:`gce.viz.overlays`.
        """
        datamodule: Any = getattr(self.trainer, "datamodule", None)
        dataset = getattr(datamodule, "datasets", {}).get("val")
        if not self.validation_image_frames or dataset is None:
            return
        # Trainer.log_dir broadcasts from rank zero: every process must ask (asked on rank zero
        # alone, it left the others waiting in their next collective and DDP validation hung).
        root = Path(self.trainer.log_dir or self.trainer.default_root_dir)
        if not self.trainer.is_global_zero:
            return
        from gce.viz.overlays import save_and_log_images, validation_images

        def prepare(batch: dict[str, Any]) -> dict[str, Any]:
            batch = self.transfer_batch_to_device(batch, self.device, 0)
            return datamodule.on_after_batch_transfer(batch, 0)

        epoch = self.current_epoch
        images = validation_images(
            self.predict_batch, dataset, self.validation_image_frames, epoch, prepare
        )
        folder = root / "images" / f"epoch_{epoch:04d}"
        save_and_log_images(images, folder, self.loggers, self.global_step)

    def on_test_epoch_end(self) -> None:
        """Score the test split, keep the table, write result pickles."""
        results = self._result_dicts("test", "test")
        if self.results_dir is not None and self.trainer.is_global_zero:  # one writer
            for key, result in results:
                write_result(Path(self.results_dir) / f"{key}.pkl", result)
        self.test_metric.update([k for k, _ in results], [r for _, r in results])
        metrics = self.test_metric.compute()
        self.last_test_result = self.test_metric.last_result
        self.test_metric.reset()
        self.last_test_metrics = {k: float(v) for k, v in metrics.items()}
        self.log_dict(
            {f"test/{k}": v for k, v in self.last_test_metrics.items()}, rank_zero_only=True
        )


def image_result(
    ground_truth: list[Any],
    predictions: list[dict[str, Any]],
    handle_visibility: list[int] | None = None,
) -> dict[str, Any]:
    """One image's standard result dict (class ids 1-based, 0 is background).

    Args:
        ground_truth: The frame's GT :class:`~gce.data.records.InstanceLabel` list, including
            objects too small to predict (they count as misses).
        predictions: Camera-frame predictions with ``category``, ``score``, ``rotation``,
            ``translation``, ``size``.
        handle_visibility: Per-GT mug handle visibility (NOCS; None: all visible).

    Returns:
        The standard keys, plus ``gt_visib_fract`` (G,) when every GT knows its visible
        fraction (:attr:`~gce.data.records.InstanceLabel.visib_fract`).
    """
    if handle_visibility is None:
        handle_visibility = [1] * len(ground_truth)
    if len(handle_visibility) != len(ground_truth):
        raise ValueError(
            f"{len(handle_visibility)} handle visibilities for {len(ground_truth)} GT objects"
        )
    gt_rt, gt_scales = (
        zip(
            *(
                nocs_transform(
                    np.asarray(g.rotation, np.float64),
                    np.asarray(g.translation, np.float64),
                    np.asarray(g.size, np.float64),
                )
                for g in ground_truth
            ),
            strict=True,
        )
        if ground_truth
        else ((), ())
    )
    pred_rt, pred_scales = (
        zip(
            *(nocs_transform(p["rotation"], p["translation"], p["size"]) for p in predictions),
            strict=True,
        )
        if predictions
        else ((), ())
    )
    result = {
        "gt_class_ids": np.array([g.category + 1 for g in ground_truth], dtype=np.int32),
        "gt_RTs": np.array(gt_rt, dtype=np.float64).reshape(-1, 4, 4),
        "gt_scales": np.array(gt_scales, dtype=np.float64).reshape(-1, 3),
        "gt_handle_visibility": np.array(handle_visibility, dtype=np.int32),
        "pred_class_ids": np.array([p["category"] + 1 for p in predictions], dtype=np.int32),
        "pred_RTs": np.array(pred_rt, dtype=np.float64).reshape(-1, 4, 4),
        "pred_scales": np.array(pred_scales, dtype=np.float64).reshape(-1, 3),
        "pred_scores": np.array([p["score"] for p in predictions], dtype=np.float64),
    }
    visib = [getattr(g, "visib_fract", None) for g in ground_truth]
    if all(v is not None for v in visib):  # the optional visibility entry (SynthCat labels)
        result["gt_visib_fract"] = np.array(visib, dtype=np.float64)
    return result
