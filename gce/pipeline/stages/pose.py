"""The ``pose`` stage: train GCE-Pose, then test on one device and keep the table (paper §4).

Builds the network from the recipe's ``pose`` components, binds the prior to the shape-stage
artifacts (when the prior uses them), trains for ``pose.epochs`` and reports the last epoch, as
the paper does; checkpoints are never selected on a test split. The test runs on a single
device (a distributed sampler pads and double counts) and writes one standard result pickle
per image into the artifact, plus the metric tables.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path
from typing import Any

import torch

from gce.config.recipe_schema import PoseConfig
from gce.errors import UserError
from gce.pipeline.runner import LAST_CHECKPOINT, Stage, StageContext
from gce.registry import Registry

NETWORK_FILE = "network.pt"
RESULTS_DIR = "results"


def build_network(pose: PoseConfig, num_categories: int, registry: Registry) -> Any:
    """Instantiate the GCE-Pose network of a validated pose section."""
    from gce.models.fusion import GCEFusionConfig
    from gce.models.gce_pose import GCEPoseNet

    prior = pose.prior.build(registry)
    fusion_spec = pose.fusion
    config = fusion_spec.config
    if isinstance(config, GCEFusionConfig):  # fill the switches that follow the prior
        config = dataclasses.replace(
            config,
            use_geometry=prior.geometry if config.use_geometry is None else config.use_geometry,
            semantic_dim=prior.semantic_dim if config.semantic_dim is None else config.semantic_dim,
        )
    fusion = registry.instantiate("gce.fusions", fusion_spec.name, config)
    return GCEPoseNet(
        pose.network,
        num_categories,
        pose.image_encoder.build(registry),
        pose.point_encoder.build(registry),
        prior,
        fusion,
        pose.observation_tokens,
    )


class PoseStage(Stage):
    """Train and test the pose network."""

    name = "pose"
    requires = ("data", "pose")

    @property
    def consumes(self) -> tuple[str, ...]:  # type: ignore[override]
        """The shape stages the prior reads (stage 2 for instances, prototypes for semantics)."""
        prior = self.loaded.registry.get("gce.priors", self._pose.prior.name)
        if prior.points is None:
            return ()
        wanted = {"shape_stage1": True, "prototypes": prior.semantic}
        wanted["shape_stage2"] = prior.points == "instance"
        return tuple(name for name, used in wanted.items() if used)

    @property
    def _pose(self) -> PoseConfig:
        pose = self.loaded.recipe.pose
        return pose if pose is not None else PoseConfig()

    def config(self) -> Any:
        """The pose section, the data node, the protocol and the result-changing trainer keys."""
        recipe = self.loaded.recipe
        trainer = recipe.trainer
        return {
            "seed": self._pose.seed,
            "pose": self._pose,
            "data": recipe.data,
            "evaluation": recipe.evaluation,
            "trainer": {
                "precision": trainer.precision,
                "devices": trainer.devices,
                "num_nodes": trainer.num_nodes,
                "strategy": trainer.strategy,
                "limit_train_batches": trainer.limit_train_batches,
                "sync_batchnorm": trainer.sync_batchnorm,
            },
        }

    def data_paths(self) -> list[Path]:
        """The dataset root."""
        return [Path(self.loaded.recipe.data.config.root)]

    def build(self, inputs: dict[str, Any]) -> tuple[Any, Any]:
        """The DataModule and the network, its prior bound to the shape artifacts."""
        recipe, registry = self.loaded.recipe, self.loaded.registry
        datamodule = recipe.data.build(registry)
        network = build_network(self._pose, len(datamodule.reader.categories), registry)
        if self.consumes:
            from gce.ssr.shape_bank import load_shape_bank

            network.prior.bind(load_shape_bank(inputs, network.fusion.prototype_tokens))
        return datamodule, network

    def task(self, network: Any, total_steps: int = 1, results_dir: Path | None = None) -> Any:
        """The LightningModule around ``network``."""
        from gce.models.losses import PoseLoss
        from gce.tasks.pose import PoseTask

        evaluation = self.loaded.recipe.evaluation
        return PoseTask(
            network,
            PoseLoss(self._pose.loss),
            self._pose.optimizer,
            evaluation.protocol,
            "legacy" if evaluation.iou == "both" else evaluation.iou,
            total_steps=total_steps,
            results_dir=results_dir,
        )

    def run(self, context: StageContext) -> dict[str, Any]:
        """Train, test on one device, write network, results and tables."""
        from gce.tasks.trainer import build_trainer

        pose = self._pose
        datamodule, network = self.build(context.inputs)
        context.log(describe_encoders(network))
        datamodule.setup("fit")
        extra: dict[str, Any] = (
            {"limit_train_batches": pose.steps_per_epoch} if pose.steps_per_epoch else {}
        )
        trainer = build_trainer(
            self.loaded,
            self.name,
            context.run_dir,
            context.run_name,
            pose.epochs,
            checkpoint_every_n_epochs=pose.checkpoint_every_n_epochs,
            check_val_every_n_epoch=pose.val_every_n_epochs,
            **extra,
        )
        steps = pose.steps_per_epoch or steps_per_process(
            datamodule.train_dataloader(), trainer.num_devices * trainer.num_nodes
        )
        task = self.task(network, steps * pose.epochs, context.artifact_dir / RESULTS_DIR)
        trainer.fit(task, datamodule=datamodule, ckpt_path=context.resume_from)
        torch.save(network.state_dict(), context.artifact_dir / NETWORK_FILE)
        last = context.run_dir / LAST_CHECKPOINT
        if last.is_file():
            shutil.copy2(last, context.artifact_dir / "last.ckpt")
        metrics = self.test(
            task, datamodule, context.artifact_dir, context.run_dir / "test", context.log
        )
        return {"test": metrics, "train_steps": steps * pose.epochs}

    def test(
        self, task: Any, datamodule: Any, out_dir: Path, run_dir: Path, log: Any = print
    ) -> dict[str, float]:
        """Test on one device; write result pickles and the tables of every IoU variant.

        The tables are computed from the written result files, so ``gce evaluate`` on
        ``out_dir/results`` prints exactly the same numbers.
        """
        from rich.console import Console

        from gce.metrics.curves import plot_curves
        from gce.metrics.evaluate import evaluate_path
        from gce.metrics.tables import rich_table, write_tables
        from gce.tasks.trainer import build_trainer

        task.results_dir = out_dir / RESULTS_DIR
        if task.results_dir.is_dir() and any(task.results_dir.iterdir()):
            raise UserError(
                f"{task.results_dir} already holds result files of an earlier test; they would "
                "be scored with the new ones. Remove the folder or choose another output folder."
            )
        tester = build_trainer(
            self.loaded,
            self.name,
            run_dir,
            "test",
            1,
            devices=1,
            strategy="auto",
            num_nodes=1,
            checkpoints=False,
        )
        tester.test(task, datamodule=datamodule, verbose=False)
        evaluation = self.loaded.recipe.evaluation
        variant = None if evaluation.iou == "both" else evaluation.iou
        console = Console(stderr=True)
        for index, result in enumerate(
            evaluate_path(task.results_dir, evaluation.protocol, iou=variant, curves=True)
        ):
            suffix = "" if index == 0 else f"-{result.iou_variant}"
            write_tables(result, out_dir, suffix=suffix)
            plot_curves(result, out_dir, suffix=suffix)
            console.print(rich_table(result))
        for caveat in result_caveats(datamodule, task.network):
            console.print(caveat)
        (out_dir / "test_metrics.json").write_text(json.dumps(task.last_test_metrics, indent=2))
        return task.last_test_metrics


def steps_per_process(loader: Any, world_size: int) -> int:
    """Optimiser steps per epoch of each of ``world_size`` processes.

    The launching process sees the whole epoch; under DDP the epoch sampler gives each process
    ``ceil(n / world_size)`` samples (padded by wrapping), batched as the loader batches them.
    """
    per_process = -(-len(loader.sampler) // max(int(world_size), 1))
    if loader.drop_last:
        return per_process // loader.batch_size
    return -(-per_process // loader.batch_size)


def result_caveats(datamodule: Any, network: Any) -> list[str]:
    """What the reader of a test table must know: synthetic data, a non-pretrained encoder."""
    notes = []
    if getattr(datamodule, "synthetic", False):
        notes.append(
            "note: these numbers come from SYNTHETIC data (SynthCat, procedural meshes and "
            "ray-cast RGB-D): they check the pipeline and are not comparable with published "
            "HouseCat6D / REAL275 results."
        )
    if not getattr(network.image_encoder, "pretrained", False):
        notes.append(f"note: {describe_encoders(network)}.")
    return notes


def describe_encoders(network: Any) -> str:
    """One line saying which image encoder runs and whether it is pretrained."""
    encoder = network.image_encoder
    name = type(encoder).__name__
    if getattr(encoder, "pretrained", False):
        return f"image encoder: {name} (pretrained weights)"
    return (
        f"image encoder: {name} — NOT PRETRAINED (random or oracle features: numbers are a "
        "pipeline check, not comparable with the paper's)"
    )
