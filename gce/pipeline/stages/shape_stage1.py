"""The ``shape_stage1`` stage: fit every category's deep linear shape model (paper §3.2).

Complete clouds of the training CAD models only (instances named in the training scenes)
come from the dataset node's :class:`~gce.data.datamodules.ShapeDataModule`; the artifact is
the versioned stage-1 format of :mod:`gce.ssr.stage1_artifact` plus the reconstruction report
(chamfer ×10⁻³ per category, the paper appendix's table).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from gce.config.stage_configs import ShapeStage1Config
from gce.pipeline.runner import Stage, StageContext

DATA_KEYS = ("root", "format", "source", "mug_frame", "seed")
"""Dataset options that change what the shape stages see (the others are loader settings)."""


def data_identity(data: Any) -> dict[str, Any]:
    """The part of a dataset node that determines the training shapes."""
    return {
        "name": data.name,
        **{k: getattr(data.config, k) for k in DATA_KEYS if hasattr(data.config, k)},
    }


class ShapeStage1Stage(Stage):
    """Train the stage-1 shape models and write their artifact and report."""

    name = "shape_stage1"
    requires = ("data",)
    # 2: the shape model gathers rows with index_select (a repeatable backward at 2 threads)
    code_version = 2

    @property
    def section(self) -> ShapeStage1Config:
        """The recipe's ``shape_stage1`` section (defaults when absent)."""
        return self.loaded.recipe.shape_stage1 or ShapeStage1Config()

    def config(self) -> Any:
        """The stage section and the dataset identity."""
        return {
            "seed": self.section.seed,
            "stage": self.section,
            "data": data_identity(self.loaded.recipe.data),
        }

    def data_paths(self) -> list[Path]:
        """The dataset root."""
        return [Path(self.loaded.recipe.data.config.root)]

    def run(self, context: StageContext) -> dict[str, Any]:
        """Fit, export the artifact, write the reconstruction report."""
        from gce.ssr.stage1_artifact import load_stage1_artifact, save_stage1_artifact
        from gce.ssr.stage1_report import reconstruction_report, write_report
        from gce.tasks.shape_stage1 import ShapeStage1Task
        from gce.tasks.trainer import build_trainer

        section = self.section
        pose_data = self.loaded.recipe.data.build(self.loaded.registry)
        datamodule = pose_data.shape_datamodule(
            1,
            cloud_points=section.cloud_points or section.num_points,
            dense_points=section.dense_points,
            shape_batch_size=section.batch_size,
            seed=section.seed,
        )
        datamodule.setup("fit")
        task = ShapeStage1Task(
            section,
            datamodule.instances,
            list(datamodule.reader.categories),
            frame=datamodule.config.cloud_frame,
        )
        trainer = build_trainer(
            self.loaded, self.name, context.run_dir, context.run_name, section.epochs
        )
        trainer.fit(task, datamodule=datamodule, ckpt_path=context.resume_from)
        task.measure(datamodule.train_dataloader())
        save_stage1_artifact(context.artifact_dir, task.to_artifact())
        report = reconstruction_report(load_stage1_artifact(context.artifact_dir))
        write_report(report, context.artifact_dir)
        write_report(report, context.run_dir)
        context.log(report.to_markdown())
        return {"chamfer_x1e-3": report.chamfer, "chamfer_average_x1e-3": report.average}
