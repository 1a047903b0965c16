"""LightningDataModules: :class:`PoseDataModule` (pose stage) and :class:`ShapeDataModule`.

Registered in ``gce.datasets`` by dataset name (one door, see pyproject):
``housecat6d`` → :class:`HouseCat6DDataModule`, ``nocs`` → :class:`NOCSDataModule`,
``synthcat`` → :class:`SynthCatDataModule` (HouseCat6D layout with ``parts`` maps). Each is a
:class:`PoseDataModule`; :meth:`PoseDataModule.shape_datamodule` builds the matching
:class:`ShapeDataModule` for shape stage 1 (complete CAD clouds of the training instances,
resampled per epoch) or stage 2 (partial observed clouds from the pose sample builder, with
the instance ids of the stage-1 code table), so one recipe ``data`` node serves every stage.

Splits (docs/reference-behaviour.md#housecat6d-layout, #nocs-layout): HouseCat6D ``scene*`` /
``val_scene*`` /
``test_scene*``; NOCS ``train`` and ``test`` (REAL275 = real/test, CAMERA25 = camera/val).
Validation uses the ``val`` split when the dataset has one and never the test split, so test
instances never reach training, validation or model selection; the shape stages only see the
instances named in the training scenes (:meth:`DatasetReader.training_instances`).

Augmentation runs in :meth:`on_after_batch_transfer` (see :mod:`gce.data.augment`): the
train and val configs are separate, test is never augmented.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sized
from typing import TYPE_CHECKING, Any, ClassVar, Literal, cast

import lightning.pytorch as pl
from torch.utils.data import DataLoader, Dataset

from gce.config.components.data import (
    AugmentConfig,
    DataConfig,
    HouseCat6DConfig,
    NOCSConfig,
    SynthCatConfig,
)
from gce.data.augment import BatchAugmenter
from gce.data.datasets import (
    EpochSampler,
    MixedPoseDataset,
    PoseDataset,
    ShapeCloudDataset,
    collate,
)
from gce.data.reader import DatasetReader
from gce.errors import DataError

if TYPE_CHECKING:
    from gce.data.synthcat.writer import GenerationSummary

__all__ = [
    "DataConfig",
    "HouseCat6DDataModule",
    "NOCSDataModule",
    "PoseDataModule",
    "ShapeDataModule",
    "SynthCatDataModule",
    "make_reader",
]

log = logging.getLogger(__name__)


def make_reader(config: DataConfig) -> DatasetReader:
    """The reader of ``config.format`` at ``config.root``."""
    if config.format == "housecat6d":
        from gce.data.housecat6d import HouseCat6D

        return HouseCat6D(config.root, extra_channels=tuple(config.extra_channels))
    if config.format == "nocs":
        from gce.data.nocs import NOCS

        return NOCS(
            config.root,
            source="real" if config.source == "camera+real" else config.source,
            # camera+real: the shape stages and the instance table see both sources' training
            # models (camera_train and real_train), the frames' reader stays REAL's.
            shape_sources=("camera", "real") if config.source == "camera+real" else None,
            test_masks=config.test_masks,
            mug_frame=config.mug_frame,
            mug_test_labels=config.mug_test_labels,
        )
    raise DataError(f"unknown dataset format {config.format!r}; use 'housecat6d' or 'nocs'.")


class _BaseDataModule(pl.LightningDataModule):
    """Shared loader construction, skip counting and augmentation dispatch."""

    Config: ClassVar[type[DataConfig]] = DataConfig

    def __init__(self, config: Any) -> None:
        super().__init__()
        if not isinstance(config, self.Config):
            raise TypeError(f"{type(self).__name__} expects a {self.Config.__name__} config")
        self.config: DataConfig = config
        self.reader = make_reader(config)
        self.skipped: list[str] = []
        self._augmenters = {
            "train": BatchAugmenter(config.augment_train, config.seed),
            "val": BatchAugmenter(config.augment_val, config.seed),
            "test": BatchAugmenter(AugmentConfig.off(), config.seed),
        }

    def _loader(self, dataset: Dataset, train: bool) -> DataLoader:
        cfg = self.config
        shuffle = train and not isinstance(dataset, MixedPoseDataset)  # keep the batch mix
        return DataLoader(
            dataset,
            batch_size=cfg.batch_size if train else cfg.eval_batch_size,
            sampler=EpochSampler(len(cast(Sized, dataset)), shuffle=shuffle, seed=cfg.seed),
            num_workers=cfg.num_workers,
            collate_fn=collate,
            drop_last=train,
            persistent_workers=cfg.num_workers > 0,
            pin_memory=False,
        )

    def _stage_name(self) -> str:
        trainer = getattr(self, "trainer", None)
        if trainer is None:
            return "test"
        if trainer.training:
            return "train"
        if trainer.validating or trainer.sanity_checking:
            return "val"
        return "test"

    def on_after_batch_transfer(self, batch: Any, dataloader_idx: int) -> Any:
        """Count skipped samples, then augment on the batch's device for the current split."""
        if isinstance(batch, dict):
            self.skipped.extend(batch.get("skipped", []))
            if "points" in batch and "rgb" in batch:
                batch = self._augmenters[self._stage_name()](batch)
        return batch

    def skip_summary(self) -> str:
        """One line per skipped sample, plus a count (empty string when none)."""
        if not self.skipped:
            return ""
        lines = [f"{len(self.skipped)} sample(s) skipped (data.skip_bad: true):", *self.skipped]
        return "\n".join(lines)

    def teardown(self, stage: str) -> None:
        """Report skipped samples once a stage ends."""
        summary = self.skip_summary()
        if summary:
            log.warning(summary)


class PoseDataModule(_BaseDataModule):
    """Pose-stage RGB-D samples as AG-Pose builds them, with on-device augmentation."""

    Config: ClassVar[type[DataConfig]] = DataConfig

    def __init__(self, config: DataConfig) -> None:
        super().__init__(config)
        self.datasets: dict[str, Dataset] = {}

    def on_after_batch_transfer(self, batch: Any, dataloader_idx: int) -> Any:
        """As the base class; a batch left without any sample stops with a :class:`DataError`.

        A training frame whose objects all lack valid depth inside their masks (empty masks,
        zero depth) is left out (with ``skip_bad``, so is any unreadable sample); when that
        empties a whole batch the pose network has nothing to train on.
        """
        if isinstance(batch, dict) and "points" not in batch:
            skipped = list(batch.get("skipped", []))
            shown = "; ".join(skipped[:3])
            if len(skipped) > 3:
                shown += f"; and {len(skipped) - 3} more"
            raise DataError(
                f"every sample of a batch was left out ({shown}). Their objects have no pixel "
                "with valid depth inside their masks (empty instance masks or zero depth) or "
                f"their files are unreadable. Inspect the frames with `gce data show "
                f"{self.config.root} --split SPLIT --index I`, run `gce data check "
                f"{self.config.root}`, and fix or remove them."
            )
        return super().on_after_batch_transfer(batch, dataloader_idx)

    @property
    def instances(self) -> list[tuple[str, int]]:
        """The training instance table ``(model_id, category)``; ``instance_id`` indexes it."""
        return self.reader.training_instances()

    def _train_dataset(self) -> Dataset:
        cfg = self.config
        if not (cfg.format == "nocs" and cfg.source == "camera+real"):
            return self._dataset("train", train=True)
        if sum(cfg.mix) != cfg.batch_size or len(cfg.mix) != 2:
            raise DataError(
                f"data.mix {list(cfg.mix)} must be two numbers (CAMERA, REAL) that sum to "
                f"data.batch_size ({cfg.batch_size})."
            )
        camera = make_reader(dataclasses.replace(cfg, source="camera"))
        parts = [self._dataset("train", True, reader=camera), self._dataset("train", True)]
        return MixedPoseDataset(parts, tuple(cfg.mix), cfg.batches_per_epoch, cfg.seed)

    def _dataset(self, split: str, train: bool, reader: DatasetReader | None = None) -> PoseDataset:
        cfg = self.config
        return PoseDataset(
            reader or self.reader,
            split,
            cfg.sample_config(),
            train=train,
            seed=cfg.seed,
            skip_bad=cfg.skip_bad,
            instance_table=[m for m, _ in self.instances],
            min_pixels=cfg.min_test_pixels,
            frame_cache=cfg.frame_cache,
        )

    def setup(self, stage: str | None = None) -> None:
        """Build the datasets ``stage`` needs (``fit``, ``validate``, ``test``, ``predict``)."""
        cfg = self.config
        if cfg.val_split == cfg.test_split:
            raise DataError(
                f"data.val_split is {cfg.val_split!r}, the test split: model selection on test "
                "data leaks it. Use the dataset's val split or null."
            )
        if stage in (None, "fit") and "train" not in self.datasets:
            self.datasets["train"] = self._train_dataset()
        wants_val = stage in (None, "fit", "validate") and "val" not in self.datasets
        if wants_val and cfg.val_split and self._has_split(cfg.val_split):
            self.datasets["val"] = self._dataset(cfg.val_split, train=False)
        if stage in (None, "test", "predict") and "test" not in self.datasets:
            self.datasets["test"] = self._dataset(cfg.test_split, train=False)
        for name in ("val", "test"):
            dataset = self.datasets.get(name)
            if dataset is not None and len(cast(Sized, dataset)) == 0:
                raise self._nothing_to_evaluate(dataset)
        for dataset in self.datasets.values():
            found = getattr(dataset, "index_skipped", [])
            self.skipped.extend(d for d in found if d not in self.skipped)

    def _nothing_to_evaluate(self, dataset: Dataset) -> DataError:
        """An evaluation split whose every instance was left out: say why, name the data."""
        split = getattr(dataset, "split", "evaluation")
        frames = len(getattr(dataset, "frames", []))
        root, pixels = self.config.root, self.config.min_test_pixels
        return DataError(
            f"{root}: the {split} split has no object to evaluate: none of the instances of its "
            f"{frames} frame(s) has more than data.min_test_pixels={pixels} pixels inside its "
            "mask with depth > 0 (empty instance masks, masks whose ids the labels do not "
            f"name, or zero depth). `gce data check {root} --deep` lists the frames; fix them, "
            "or lower data.min_test_pixels."
        )

    def _has_split(self, split: str) -> bool:
        return split in self.reader.splits and self.reader.frames_exist(split)

    def train_dataloader(self) -> DataLoader:
        """Shuffled per epoch, one random instance per image."""
        return self._loader(self.datasets["train"], train=True)

    def val_dataloader(self) -> DataLoader | list:
        """Every instance of the val split (empty when the dataset has none)."""
        if "val" not in self.datasets:
            return []
        return self._loader(self.datasets["val"], train=False)

    def test_dataloader(self) -> DataLoader:
        """Every instance of the test split with more than ``min_test_pixels`` pixels."""
        return self._loader(self.datasets["test"], train=False)

    def predict_dataloader(self) -> DataLoader:
        """Same as :meth:`test_dataloader`."""
        return self.test_dataloader()

    def shape_datamodule(self, stage: int, **options: Any) -> ShapeDataModule:
        """The shape-stage DataModule on the same dataset (options: :class:`ShapeConfig`)."""
        fields = {
            f.name: getattr(self.config, f.name)
            for f in dataclasses.fields(DataConfig)
            if f.name not in ("augment_train", "augment_val")
        }
        fields.update(options)
        return ShapeDataModule(ShapeConfig(**fields, stage=stage))


def _stage2_augment() -> AugmentConfig:
    """The paper's stage-2 augmentation: rotations up to 20° on all axes with p 0.5 (§A.2)."""
    return AugmentConfig(photometric=False, geometric_p=0.5, scale_range=(1.0, 1.0), shift=0.0)


@dataclasses.dataclass
class ShapeConfig(DataConfig):
    """Options of the shape stages on top of :class:`DataConfig`.

    Attributes:
        stage: 1 (complete CAD clouds) or 2 (partial observed clouds).
        cloud_points: Points per complete cloud (stage 1; paper: 1024).
        dense_points: Area-weighted samples FPS draws from (paper appendix: ~10k).
        cloud_frame: ``nocs`` (divided by the box diagonal) or ``metric``.
        shape_batch_size: Stage-1 batch size (deep-linear-shapes: min(128, #instances)).
        augment_train: Stage-2 augmentation (default: rotations ≤ 20° with p 0.5).
    """

    stage: int = 1
    cloud_points: int = 1024
    dense_points: int = 10000
    cloud_frame: Literal["nocs", "metric"] = "nocs"
    shape_batch_size: int = 128
    augment_train: AugmentConfig = dataclasses.field(default_factory=_stage2_augment)


class ShapeDataModule(_BaseDataModule):
    """Shape stages: complete training clouds (stage 1) or partial observed clouds (stage 2)."""

    Config: ClassVar[type[DataConfig]] = ShapeConfig
    config: ShapeConfig

    def __init__(self, config: ShapeConfig) -> None:
        super().__init__(config)
        if config.stage not in (1, 2):
            raise DataError(f"shape stage must be 1 or 2, got {config.stage}.")
        self.dataset: Dataset | None = None

    @property
    def instances(self) -> list[tuple[str, int]]:
        """The training instance table; stage-1 codes and stage-2 targets are indexed by it."""
        return self.reader.training_instances()

    def setup(self, stage: str | None = None) -> None:
        """Build the training dataset of the configured shape stage."""
        if self.dataset is not None:
            return
        cfg = self.config
        if cfg.stage == 1:
            self.dataset = ShapeCloudDataset(
                self.reader,
                self.instances,
                points=cfg.cloud_points,
                dense=cfg.dense_points,
                frame=cfg.cloud_frame,
                seed=cfg.seed,
                skip_bad=cfg.skip_bad,
            )
        else:
            self.dataset = PoseDataset(
                self.reader,
                "train",
                cfg.sample_config(),
                train=True,
                seed=cfg.seed,
                skip_bad=cfg.skip_bad,
                instance_table=[m for m, _ in self.instances],
            )

    def train_dataloader(self) -> DataLoader:
        """Stage 1: one cloud per instance per epoch; stage 2: one instance per image."""
        assert self.dataset is not None, "call setup() first"
        if self.config.stage == 1:
            cfg = self.config
            return DataLoader(
                self.dataset,
                batch_size=min(cfg.shape_batch_size, len(cast(Sized, self.dataset))),
                sampler=EpochSampler(len(cast(Sized, self.dataset)), shuffle=True, seed=cfg.seed),
                num_workers=cfg.num_workers,
                collate_fn=collate,
                persistent_workers=cfg.num_workers > 0,
            )
        return self._loader(self.dataset, train=True)


class HouseCat6DDataModule(PoseDataModule):
    """HouseCat6D (10 classes, 852×1096 RGB-D), pose samples as AG-Pose builds them."""

    Config = HouseCat6DConfig


class SynthCatDataModule(PoseDataModule):
    """SynthCat, the embedded procedural dataset in the HouseCat6D layout (with part maps)."""

    synthetic = True
    """Results on it are a pipeline check; the pose stage says so under its test table."""

    Config = SynthCatConfig

    @classmethod
    def prepare(cls, config: SynthCatConfig, log: Any = print) -> None:
        """Generate SynthCat into ``config.root`` when the recipe asks for it."""
        summary = cls.generate(config)
        if summary is not None:
            log(f"SynthCat (synthetic data) at {summary.root}: {summary.frames} frames")

    @classmethod
    def generate(
        cls, config: SynthCatConfig, *, force: bool = False, progress: bool = True
    ) -> GenerationSummary | None:
        """Generate ``config.generate`` into ``config.root`` (``gce data synth --recipe`` too).

        Returns:
            The generator's summary, or None when the recipe has no ``generate`` section.
        """
        options = config.generate
        if options is None:
            return None
        from gce.data.synthcat import generate

        return generate(
            config.root,
            scenes=options.scenes,
            frames_per_scene=options.frames_per_scene,
            instances_per_category=options.instances_per_category,
            heldout_per_category=options.heldout_per_category,
            val_scenes=options.val_scenes,
            val_heldout_per_category=options.val_heldout_per_category,
            test_scenes=options.test_scenes,
            size=(options.width, options.height),
            categories=options.categories,
            objects_per_scene=cast(tuple[int, int], tuple(options.objects_per_scene)),
            seed=options.seed,
            workers=options.workers,
            difficulty=options.difficulty,
            force=force,
            progress=progress,
        )


class NOCSDataModule(PoseDataModule):
    """NOCS REAL275 / CAMERA25 in the DPDN/SPD-preprocessed layout (6 classes)."""

    Config = NOCSConfig
