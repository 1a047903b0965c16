"""The ``shape_stage2`` stage: train the shape-code regressor on partial clouds (paper §3.2).

Reads the stage-1 artifact (frozen c^k, V^k and the code table ā, s̄), trains
:class:`~gce.tasks.shape_stage2.ShapeStage2Task` on the training scenes' observed partial
clouds (``ShapeDataModule`` stage 2, the paper's rotation augmentation), writes the regressor
artifact (:mod:`gce.ssr.stage2_artifact`), then scores the reconstruction of every object
view of the validation split (new views of training instances or validation-only instances;
never a test scene) side by side with the category prototype alone (:mod:`gce.ssr.stage2_report`).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gce.config.stage_configs import ShapeStage2Config
from gce.errors import DataError
from gce.pipeline.runner import Stage, StageContext
from gce.pipeline.stages.shape_stage1 import data_identity
from gce.pipeline.store import canonical_json
from gce.registry import Registry, component_node

__all__ = ["ShapeStage2Stage", "check_instance_order", "complete_clouds", "encoder_node"]


def encoder_node(value: Any, registry: Registry) -> dict[str, Any]:
    """The full ``gce.encoders`` node (name and every Config field) of a recipe value."""
    if isinstance(value, Mapping):
        config = registry.validate("gce.encoders", value, path="shape_stage2.encoder")
        return json.loads(canonical_json(component_node(str(value["name"]), config)))
    return json.loads(canonical_json(component_node(value.name, value.config)))


def complete_clouds(
    reader: Any, model_ids: Sequence[str], points: int, dense: int, frame: str
) -> torch.Tensor:
    """Complete clouds ``(B, points, 3)`` of CAD models in the stage-1 frame.

    The reader's fixed FPS cloud, divided by the model's box diagonal in the ``nocs`` frame,
    exactly as :class:`gce.data.datasets.ShapeCloudDataset` normalises stage 1's clouds.
    """
    clouds = []
    for model_id in model_ids:
        cloud = np.asarray(reader.model_cloud(model_id, points, dense), dtype=np.float64)
        if frame == "nocs":
            cloud = cloud / float(np.linalg.norm(reader.model_size(model_id)))
        clouds.append(torch.from_numpy(cloud.astype(np.float32)))
    return torch.stack(clouds)


def check_instance_order(
    table: Sequence[tuple[str, int]], stage1_rows: Sequence[tuple[str, int]], where: str
) -> None:
    """Raise :class:`DataError` unless the data's instance table is stage 1's code table."""
    table, stage1_rows = list(table), list(stage1_rows)
    if table == stage1_rows:
        return
    first = next(
        (j for j, (a, b) in enumerate(zip(table, stage1_rows, strict=False)) if a != b),
        min(len(table), len(stage1_rows)),
    )
    found = table[first] if first < len(table) else None
    expected = stage1_rows[first] if first < len(stage1_rows) else None
    raise DataError(
        f"{where}: the dataset's training instance table ({len(table)} rows) is not the stage-1 "
        f"code table ({len(stage1_rows)} rows): row {first} is {found} in the data but "
        f"{expected} in stage 1. The stage-1 artifact was trained on other data; rerun "
        "`gce fit RECIPE --stage shape_stage1 --force`."
    )


class ShapeStage2Stage(Stage):
    """Train the stage-2 regressor, write its artifact and the partial-input report."""

    name = "shape_stage2"
    # 2: the regressor gathers per-category weights with index_select (a backward
    # that repeats at two threads)
    code_version = 2
    consumes = ("shape_stage1",)
    requires = ("data",)

    @property
    def section(self) -> ShapeStage2Config:
        """The recipe's ``shape_stage2`` section (defaults when absent)."""
        return self.loaded.recipe.shape_stage2 or ShapeStage2Config()

    def config(self) -> Any:
        """The stage section (full encoder node), the dataset identity and point sampling.

        Only the data options that change the observed points enter (not the image size or
        the model points the pose stage uses), so a pose-side data change keeps stage 2.
        """
        section, data = self.section, self.loaded.recipe.data
        stage = json.loads(canonical_json(section))
        stage["encoder"] = encoder_node(section.encoder, self.loaded.registry)
        cfg = data.config
        sample = cfg.sample_config()
        return {
            "seed": section.seed,
            "stage": stage,
            "data": data_identity(data),
            "points": {
                "num_points": section.num_points or sample.num_points,
                "fill_depth": sample.fill_depth,
                "point_jitter": sample.point_jitter,
                "crop": [sample.crop_multiple, sample.crop_max],
            },
            "val": {"split": cfg.val_split, "min_pixels": cfg.min_test_pixels},
        }

    def components(self) -> list[tuple[str, str]]:
        """The dataset node and the point encoder (held as a plain node in :meth:`config`)."""
        encoder = self.section.encoder
        name = encoder["name"] if isinstance(encoder, Mapping) else encoder.name
        found = super().components()
        key = ("gce.encoders", str(name))
        return found if key in found else [*found, key]

    def data_paths(self) -> list[Path]:
        """The dataset root."""
        return [Path(self.loaded.recipe.data.config.root)]

    def _datamodule(self, pose_data: Any) -> Any:
        from gce.data.augment import AugmentConfig

        section = self.section
        augment = AugmentConfig(
            photometric=False,
            geometric=section.augment_p > 0,
            geometric_p=section.augment_p,
            rotation_deg=section.augment_rotation_deg,
            scale_range=(1.0, 1.0),
            shift=0.0,
        )
        options: dict[str, Any] = {
            "batch_size": section.batch_size,
            "seed": section.seed,
            "augment_train": augment,
        }
        if section.num_points is not None:
            options["num_points"] = section.num_points
        return pose_data.shape_datamodule(2, **options)

    def run(self, context: StageContext) -> dict[str, Any]:
        """Fit, export the regressor, score it against the prototypes on the val split."""
        from gce.ssr.shape_bank import ShapeBank
        from gce.ssr.stage1_artifact import load_stage1_artifact
        from gce.ssr.stage2_artifact import (
            Stage2Artifact,
            build_regressor,
            load_stage2_artifact,
            save_stage2_artifact,
        )
        from gce.tasks.shape_stage2 import ShapeStage2Task
        from gce.tasks.trainer import build_trainer

        section, registry = self.section, self.loaded.registry
        stage1_dir = context.inputs["shape_stage1"].path
        stage1 = load_stage1_artifact(stage1_dir)
        pose_data = self.loaded.recipe.data.build(registry)
        datamodule = self._datamodule(pose_data)
        check_instance_order(
            datamodule.instances,
            [(item.model_id, item.category) for item in stage1.instances],
            str(stage1_dir),
        )
        if list(datamodule.reader.categories) != stage1.category_names:
            raise DataError(
                f"{stage1_dir}: stage-1 categories {stage1.category_names} differ from the "
                f"dataset's {list(datamodule.reader.categories)}; rerun stage 1 on this data."
            )
        datamodule.setup("fit")
        images = len(datamodule.dataset)
        if images < datamodule.config.batch_size:
            context.log(
                f"[shape_stage2] {images} training images < batch_size "
                f"{datamodule.config.batch_size}: using batches of {images}"
            )
            datamodule.config = dataclasses.replace(datamodule.config, batch_size=images)
        cloud_points = stage1.config.get("cloud_points") or stage1.num_points
        dense = int(stage1.config.get("dense_points", 10000))
        model_ids = [item.model_id for item in stage1.instances]
        targets = complete_clouds(datamodule.reader, model_ids, cloud_points, dense, stage1.frame)
        node = encoder_node(section.encoder, registry)
        regressor = build_regressor(
            node,
            len(stage1.category_names),
            stage1.num_basis,
            section.head_hidden,
            stage1.scale_parametrisation,
            section.shared_encoder,
            registry,
        )
        task = ShapeStage2Task(section, regressor, stage1, targets)
        # per-category encoders: a batch leaves some unused (DDP must look for them), and each
        # process runs another set, so synchronised BatchNorm would pair mismatched layers
        per_category = not section.shared_encoder
        options: dict[str, Any] = {"sync_batchnorm": False} if per_category else {}
        trainer = build_trainer(
            self.loaded,
            self.name,
            context.run_dir,
            context.run_name,
            section.epochs,
            find_unused_parameters=per_category,
            **options,
        )
        trainer.fit(task, datamodule=datamodule, ckpt_path=context.resume_from)
        config = json.loads(canonical_json(section))
        config["encoder"] = node
        save_stage2_artifact(
            context.artifact_dir,
            Stage2Artifact(regressor.cpu(), stage1.category_names, node, stage1.frame, config),
        )
        # score what was written, through the bank the pose priors use
        bank = ShapeBank.from_artifacts(
            stage1, load_stage2_artifact(context.artifact_dir, registry).regressor
        )
        extra: dict[str, Any] = {}
        loader = self._val_loader(datamodule)
        if loader is None:
            context.log("[shape_stage2] the dataset has no val split: no partial-input report")
            return extra
        from gce.ssr.stage2_report import evaluate_stage2, write_stage2_report

        cache: dict[str, torch.Tensor] = {}

        def lookup(ids: list[str]) -> torch.Tensor:
            for model_id in set(ids) - set(cache):
                cache[model_id] = complete_clouds(
                    datamodule.reader, [model_id], cloud_points, dense, stage1.frame
                )[0]
            return torch.stack([cache[m] for m in ids])

        split = str(datamodule.config.val_split)
        report = evaluate_stage2(bank, loader, lookup, split)
        write_stage2_report(report, context.artifact_dir)
        write_stage2_report(report, context.run_dir)
        context.log(report.to_markdown())
        return {
            "val_split": split,
            "stage2_chamfer_x1e-3": report.stage2,
            "prototype_chamfer_x1e-3": report.prototype,
            "stage2_average_x1e-3": report.stage2_average,
            "prototype_average_x1e-3": report.prototype_average,
        }

    def _val_loader(self, datamodule: Any) -> Any:
        """Every object view of the val split, un-augmented (``None`` without a val split)."""
        from torch.utils.data import DataLoader

        from gce.data.datasets import EpochSampler, PoseDataset, collate

        cfg, reader = datamodule.config, datamodule.reader
        split = cfg.val_split
        if split is None or split not in reader.splits or not reader.frames_exist(split):
            return None
        if split == cfg.test_split or str(split).startswith("test"):
            raise DataError(
                f"data.val_split is {split!r}, a test split: stage 2 never scores on test data. "
                "Use the dataset's val split or null."
            )
        dataset = PoseDataset(
            reader,
            split,
            cfg.sample_config(),
            train=False,
            seed=cfg.seed,
            skip_bad=cfg.skip_bad,
            instance_table=[m for m, _ in datamodule.instances],
            min_pixels=cfg.min_test_pixels,
        )
        return DataLoader(
            dataset,
            batch_size=cfg.eval_batch_size,
            sampler=EpochSampler(len(dataset), shuffle=False, seed=cfg.seed),
            num_workers=0,
            collate_fn=collate,
        )
