"""The ``pose`` stage: train GCE-Pose, then test on one device and keep the table (paper §4).

Builds the network from the recipe's ``pose`` components, binds the prior to the shape-stage
artifacts (when the prior uses them), trains for ``pose.epochs`` and reports the last epoch, as
the paper does; checkpoints are never selected on a test split. The test runs on a single
device (a distributed sampler pads and double counts) and writes one standard result pickle
per image into the artifact, plus the metric tables.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import torch

from gce.config.recipe_schema import PoseConfig
from gce.config.wiring import check_built, component_label, wire_pose
from gce.console import console as make_console
from gce.errors import RecipeError, UserError
from gce.pipeline.runner import LAST_CHECKPOINT, Stage, StageContext
from gce.registry import Registry

NETWORK_FILE = "network.pt"
RESULTS_DIR = "results"


def build_network(
    pose: PoseConfig,
    num_categories: int,
    registry: Registry,
    data: Any = None,
    prototype_encoder: Any = None,
) -> Any:
    """Instantiate the GCE-Pose network of a validated pose section.

    Widths the recipe leaves ``null`` are filled in from the components that provide them
    (:func:`gce.config.wiring.wire_pose`); built components whose configs declare no width
    are checked after building (:func:`gce.config.wiring.check_built`).

    Args:
        pose: The pose section.
        num_categories: Classes of the dataset.
        registry: Registry the recipe was validated with.
        data: The recipe's ``data`` component (for ``num_points``), when known.
        prototype_encoder: ``prototypes.image_encoder`` when the recipe sets one.

    Raises:
        RecipeError: The components' widths do not fit.
    """
    from gce.models.gce_pose import GCEPoseNet

    wiring = wire_pose(pose, data, registry, prototype_encoder)
    if wiring.problems:
        raise RecipeError(_problems("the pose network's components do not fit", wiring.problems))
    prior = pose.prior.build(registry)
    fusion = pose.fusion.build(registry, wiring.fusion)
    point_encoder = pose.point_encoder.build(registry, wiring.point_encoder)
    labels = [
        component_label("point encoder", pose.point_encoder, registry),
        component_label("prior", pose.prior, registry),
        component_label("fusion", pose.fusion, registry),
    ]
    num_points = getattr(getattr(data, "config", None), "num_points", None)
    problems = check_built(pose, point_encoder, prior, fusion, num_points, labels)
    if problems:
        raise RecipeError(_problems("the pose network's components do not fit", problems))
    return GCEPoseNet(
        pose.network,
        num_categories,
        pose.image_encoder.build(registry),
        point_encoder,
        prior,
        fusion,
        pose.observation_tokens,
    )


def _problems(what: str, problems: list[str]) -> str:
    return f"{what}:\n" + "\n".join(f"  - {line}" for line in problems)


class PoseStage(Stage):
    """Train and test the pose network."""

    name = "pose"
    # 2: the keypoint NOCS head gathers per-category weights with index_select (a backward
    # that repeats at two threads)
    code_version = 2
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
        """The dataset root and the image encoder's weights file, if any (by content)."""
        from gce.pipeline.stages.prototypes import encoder_weights_file

        paths = [Path(self.loaded.recipe.data.config.root)]
        weights = encoder_weights_file(self._pose.image_encoder, self.loaded.registry)
        if weights is not None and Path(weights).exists():
            paths.append(Path(weights))
        return paths

    def preflight(self) -> None:
        """A prior that reads the shape stages needs a stage-1 model of every category it sees.

        Stage 1 fits the categories of the training instances only; a category that appears
        in the pose stage's splits without a training instance would stop the pose stage after
        both shape stages have trained (the shape bank has no model of it).

        Raises:
            DataError: Naming the categories, the split and a frame where they appear.
        """
        from gce.errors import DataError

        if not self.consumes:
            return
        data = self.loaded.recipe.data
        reader = data.build(self.loaded.registry).reader
        trained = {category for _, category in reader.training_instances()}
        cfg = data.config
        splits = ["train", cfg.val_split, cfg.test_split]
        missing: dict[str, tuple[str, str]] = {}
        for split in dict.fromkeys(s for s in splits if s):
            if split not in reader.splits or not reader.frames_exist(split):
                continue
            for record in reader.frames(split):
                reader.load_labels(record)
                for instance in record.instances or []:
                    name = reader.categories[instance.category]
                    if instance.category not in trained and name not in missing:
                        missing[name] = (split, record.key)
        if missing:
            where = "; ".join(f"{n} (in {s}, e.g. {k})" for n, (s, k) in missing.items())
            raise DataError(
                f"pose.prior '{self._pose.prior.name}' reads the shape stages, but these "
                f"categories have no training instance for stage 1 to fit: {where}. Nothing "
                "was trained. Add training instances of them (SynthCat: list them in "
                "data.generate.categories with instances_per_category >= 1), leave their "
                "objects out of the dataset, or use prior 'none'."
            )

    def build(self, inputs: dict[str, Any]) -> tuple[Any, Any]:
        """The DataModule and the network, its prior bound to the shape artifacts."""
        recipe, registry = self.loaded.recipe, self.loaded.registry
        datamodule = recipe.data.build(registry)
        prototypes = recipe.prototypes.image_encoder if recipe.prototypes is not None else None
        network = build_network(
            self._pose, len(datamodule.reader.categories), registry, recipe.data, prototypes
        )
        if self.consumes:
            from gce.ssr.shape_bank import load_shape_bank

            network.prior.bind(load_shape_bank(inputs, network.fusion.prototype_tokens))
        if recipe.trainer.compile:
            network.compile_dense()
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
        ``out_dir/results`` prints exactly the same numbers; each is also broken down by the
        GT's visible fraction (``--by visibility``), or says that the data lacks it.
        """
        from gce.metrics.curves import plot_curves
        from gce.metrics.evaluate import evaluate_path
        from gce.metrics.tables import (
            rich_table,
            rich_visibility_table,
            visibility_note,
            write_tables,
        )
        from gce.metrics.visibility import DEFAULT_BINS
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
        console = make_console(stderr=True)
        evaluated = evaluate_path(
            task.results_dir,
            evaluation.protocol,
            iou=variant,
            curves=True,
            visibility_bins=DEFAULT_BINS,
        )
        for index, result in enumerate(evaluated):
            suffix = "" if index == 0 else f"-{result.iou_variant}"
            write_tables(result, out_dir, suffix=suffix)
            plot_curves(result, out_dir, suffix=suffix)
            console.print(rich_table(result))
            binned = rich_visibility_table(result)
            console.print(binned if binned is not None else visibility_note(result))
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
