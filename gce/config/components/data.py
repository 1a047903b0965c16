"""Torch-free configs of the datasets (``gce.datasets``): loaders, samples, augmentation.

The DataModules of :mod:`gce.data.datamodules`, the sample builder of :mod:`gce.data.sample`
and the augmenter of :mod:`gce.data.augment` read these; a recipe's ``data`` node is validated
against them without importing torch or Lightning. Defaults follow the paper (§4.1) and
AG-Pose (``provider/housecat6d_dataset.py``).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from gce.config.components.difficulty import DifficultyConfig
from gce.config.schema import AT_LEAST_ONE, NON_NEGATIVE, POSITIVE, PROBABILITY, bounded
from gce.registry import PluginSpec


@dataclasses.dataclass
class SampleConfig:
    """How a sample is built (defaults: the paper / AG-Pose configuration).

    Attributes:
        num_points: N, observed points per sample.
        image_size: S, side of the resized crop.
        model_points: M, points of the complete model cloud (0: leave ``model_points`` out).
        fill_depth: Hole-fill the depth (IP-Basic multiscale) before masking, as AG-Pose.
        point_jitter: Add N(0, 1 mm) clipped to ±5 mm to training points, as AG-Pose.
        crop_multiple: The crop side is rounded up to a multiple of this.
        crop_max: The crop side is capped at this (AG-Pose: 440). The side is also capped at
            the image's shorter side so small images (SynthCat, fixtures) stay inside.
        symmetric_canonical: Replace symmetric classes' rotation by the max-trace one.
        extra_channels: Extra per-frame maps to crop when the frame has them (``parts``).
    """

    num_points: int = bounded(1024, AT_LEAST_ONE)
    image_size: int = bounded(224, AT_LEAST_ONE)
    model_points: int = bounded(1024, NON_NEGATIVE)
    fill_depth: bool = True
    point_jitter: bool = True
    crop_multiple: int = bounded(40, AT_LEAST_ONE)
    crop_max: int = bounded(440, AT_LEAST_ONE)
    symmetric_canonical: bool = True
    extra_channels: tuple[str, ...] = ("parts",)


def _check_jitter(value: tuple[float, ...]) -> str | None:
    """Why ``color_jitter`` is not ColorJitter's (brightness, contrast, saturation, hue)."""
    if len(value) != 4:
        return f"{list(value)} has {len(value)} values; give brightness, contrast, saturation, hue."
    if min(value) < 0 or value[3] > 0.5:
        return f"{list(value)} is out of range: each value >= 0, and the hue (last) <= 0.5."
    return None


@dataclasses.dataclass
class AugmentConfig:
    """Augmentation of one split (defaults: AG-Pose training).

    Attributes:
        photometric: Apply the RGB steps below.
        color_jitter: Brightness, contrast, saturation, hue of ColorJitter (all 0: off).
        hsv_boost: AG-Pose's always-on saturation / value boost.
        sharpen_p: Probability of sharpening.
        motion_blur_p: Probability of a motion blur (kernel 3-15 px).
        gaussian_blur_p: Probability of a Gaussian blur (3×3 or 5×5, σ up to 1).
        pixel_noise: Add AG-Pose's per-pixel Gaussian noise.
        geometric: Apply the 3D point augmentation.
        geometric_p: Probability per sample of the 3D augmentation (the paper's shape stage 2
            rotates with p 0.5; AG-Pose always augments).
        rotation_deg: Half-range of each Euler angle, degrees.
        scale_range: Range of the isotropic scale Δs.
        shift: Half-range of each component of Δt, metres.
    """

    photometric: bool = True
    color_jitter: tuple[float, ...] = dataclasses.field(
        default=(0.4, 0.4, 0.4, 0.3), metadata={"check": _check_jitter}
    )
    hsv_boost: bool = True
    sharpen_p: float = bounded(0.2, PROBABILITY)
    motion_blur_p: float = bounded(0.2, PROBABILITY)
    gaussian_blur_p: float = bounded(0.2, PROBABILITY)
    pixel_noise: bool = True
    geometric: bool = True
    geometric_p: float = bounded(1.0, PROBABILITY)
    rotation_deg: float = bounded(20.0, (0, 180))
    scale_range: tuple[float, ...] = bounded((0.8, 1.2), POSITIVE)
    shift: float = bounded(0.02, NON_NEGATIVE)

    @classmethod
    def off(cls) -> AugmentConfig:
        """No augmentation (validation and test)."""
        return cls(photometric=False, geometric=False)


@dataclasses.dataclass
class DataConfig:
    """Dataset, loader, sample and augmentation options of a pose DataModule.

    Attributes:
        root: Dataset root folder.
        format: Layout: ``housecat6d`` (also SynthCat) or ``nocs``.
        batch_size: Training batch size (paper: 36).
        eval_batch_size: Validation / test batch size.
        num_workers: DataLoader worker processes.
        seed: Base seed of every per-sample draw (with epoch and index).
        skip_bad: Skip unreadable samples and count them instead of stopping.
        num_points: Observed points per sample (paper: 1024).
        image_size: Crop side after resizing (paper: 224).
        model_points: Points of the model cloud per sample (0: none).
        fill_depth: IP-Basic hole filling of the depth, as AG-Pose.
        point_jitter: AG-Pose's ±5 mm training point noise.
        extra_channels: Extra per-frame maps to crop when present (``parts`` for SynthCat).
        min_test_pixels: Evaluation keeps instances with more valid pixels than this.
        frame_cache: Decoded, hole-filled frames kept in memory per dataset (least recently
            used out). 1 re-reads a frame for every sample drawn from another frame (the
            only sensible value for HouseCat6D's 20k training frames); a small dataset such as
            the SynthCat demo fits whole and then costs the PNG decoding and depth filling
            once instead of every epoch.
        val_split: Split used for validation (``None``: no validation loop). Never ``test``.
        test_split: Split used by ``gce test``.
        augment_train: Augmentation of training batches.
        augment_val: Augmentation of validation batches (off by default).
        source: NOCS only: ``real`` (REAL275), ``camera`` (CAMERA25) or ``camera+real``
            (train on both with a fixed per-batch mix, test on REAL275, as AG-Pose).
        mix: ``camera+real`` only: CAMERA and REAL samples per training batch (AG-Pose:
            30 + 10; ``batch_size`` must be their sum).
        batches_per_epoch: ``camera+real`` only: training batches per epoch (AG-Pose: 4000).
        test_masks: NOCS only: ``segmentation`` (the shipped Mask R-CNN results, as AG-Pose)
            or ``gt`` (GT masks and labels).
        mug_frame: NOCS only: frame of mug models and poses, ``spd`` (origin on the symmetry
            axis, SPD's ``mug_meta`` re-labelling; what the model pickles hold) or ``nocs``.
        mug_test_labels: NOCS only: frame the test ``_label.pkl`` mug poses are in (``nocs``
            for DPDN / AG-Pose preprocessing, ``spd`` for SPD's).
    """

    root: str = "data/housecat6d"
    format: Literal["housecat6d", "nocs"] = "housecat6d"
    batch_size: int = bounded(36, AT_LEAST_ONE)
    eval_batch_size: int = bounded(36, AT_LEAST_ONE)
    num_workers: int = bounded(4, NON_NEGATIVE)
    seed: int = bounded(0, NON_NEGATIVE)
    skip_bad: bool = False
    num_points: int = bounded(1024, AT_LEAST_ONE)
    image_size: int = bounded(224, AT_LEAST_ONE)
    model_points: int = bounded(1024, NON_NEGATIVE)
    fill_depth: bool = True
    point_jitter: bool = True
    extra_channels: tuple[str, ...] = ("parts",)
    min_test_pixels: int = bounded(16, NON_NEGATIVE)
    frame_cache: int = bounded(1, AT_LEAST_ONE)
    val_split: str | None = "val"
    test_split: str = "test"
    augment_train: AugmentConfig = dataclasses.field(default_factory=AugmentConfig)
    augment_val: AugmentConfig = dataclasses.field(default_factory=AugmentConfig.off)
    source: Literal["real", "camera", "camera+real"] = "real"
    mix: tuple[int, ...] = bounded((30, 10), NON_NEGATIVE)
    batches_per_epoch: int = bounded(4000, AT_LEAST_ONE)
    test_masks: Literal["segmentation", "gt"] = "segmentation"
    mug_frame: Literal["spd", "nocs"] = "spd"
    mug_test_labels: Literal["nocs", "spd"] = "nocs"

    def sample_config(self) -> SampleConfig:
        """The :class:`SampleConfig` these options give."""
        return SampleConfig(
            num_points=self.num_points,
            image_size=self.image_size,
            model_points=self.model_points,
            fill_depth=self.fill_depth,
            point_jitter=self.point_jitter,
            extra_channels=tuple(self.extra_channels),
        )


@dataclasses.dataclass
class HouseCat6DConfig(DataConfig):
    """HouseCat6D options (``format`` fixed to ``housecat6d``)."""

    root: str = "data/housecat6d"
    format: Literal["housecat6d", "nocs"] = "housecat6d"


@dataclasses.dataclass
class SynthGenerateConfig:
    """How to generate SynthCat when the recipe asks for it (``gce data synth`` options).

    Attributes:
        scenes: Training scenes.
        frames_per_scene: Frames per scene.
        instances_per_category: Training instances per category.
        heldout_per_category: Held-out instances per category (test scenes only).
        val_scenes: Validation scenes.
        val_heldout_per_category: Instances per category seen only in the validation scenes
            (0: the validation scenes show training instances).
        test_scenes: Test scenes (held-out instances).
        width: Frame width in pixels.
        height: Frame height in pixels.
        categories: Categories to build (None: all ten).
        objects_per_scene: Range of objects per scene.
        seed: Dataset seed (the same options always give byte-identical files).
        workers: Parallel worker processes.
        difficulty: Occluders, truncation, transparent depth and noise: a preset (``clean``,
            ``moderate``, ``hard``) and optional per-field overrides (``docs/synthcat.md``).
    """

    scenes: int = bounded(8, NON_NEGATIVE)
    frames_per_scene: int = bounded(8, AT_LEAST_ONE)
    instances_per_category: int = bounded(4, AT_LEAST_ONE)
    heldout_per_category: int = bounded(1, NON_NEGATIVE)
    val_scenes: int = bounded(1, NON_NEGATIVE)
    val_heldout_per_category: int = bounded(0, NON_NEGATIVE)
    test_scenes: int = bounded(2, NON_NEGATIVE)
    width: int = bounded(320, AT_LEAST_ONE)
    height: int = bounded(240, AT_LEAST_ONE)
    categories: list[str] | None = None
    objects_per_scene: tuple[int, int] = bounded((4, 6), AT_LEAST_ONE)
    seed: int = bounded(0, NON_NEGATIVE)
    workers: int = bounded(0, NON_NEGATIVE)
    difficulty: DifficultyConfig = dataclasses.field(default_factory=DifficultyConfig)


@dataclasses.dataclass
class SynthCatConfig(DataConfig):
    """SynthCat options (HouseCat6D layout, ``parts`` maps read).

    Attributes:
        generate: Generate the dataset into ``root`` before the stages run (a complete
            identical dataset already there is left alone); None: ``root`` must exist.
    """

    root: str = "data/synthcat"
    format: Literal["housecat6d", "nocs"] = "housecat6d"
    generate: SynthGenerateConfig | None = None


@dataclasses.dataclass
class NOCSConfig(DataConfig):
    """NOCS options (``format`` fixed to ``nocs``; no val split)."""

    root: str = "data/nocs"
    format: Literal["housecat6d", "nocs"] = "nocs"
    val_split: str | None = None


_DATA = "gce.data.datamodules"

HOUSECAT6D = PluginSpec(
    HouseCat6DConfig,
    f"{_DATA}:HouseCat6DDataModule",
    "datamodule",
    description="HouseCat6D (10 classes, 852×1096 RGB-D), pose samples as AG-Pose builds them.",
)
SYNTHCAT = PluginSpec(
    SynthCatConfig,
    f"{_DATA}:SynthCatDataModule",
    "datamodule",
    traits={"synthetic": True},
    description="SynthCat, the embedded procedural dataset in the HouseCat6D layout (with part "
    "maps).",
)
NOCS = PluginSpec(
    NOCSConfig,
    f"{_DATA}:NOCSDataModule",
    "datamodule",
    description="NOCS REAL275 / CAMERA25 in the DPDN/SPD-preprocessed layout (6 classes).",
)
