"""The recipe skeleton: the typed top level of a ``recipes/*.yaml`` file.

A recipe names the stages to run and configures each one. Its top-level sections are the
dataclasses below; component nodes (``{name: <registered name>, ...}``) are declared with
:func:`gce.config.schema.component_field` and validated against the selected plugin's ``Config`` in
the second validation phase (see :mod:`gce.config.recipe`).

The stage sections follow the pipeline of the paper (§3): ``shape_stage1`` (deep linear shape
model, §3.2), ``prototypes`` (semantic prototypes, §3.2 and appendix), ``shape_stage2``
(shape-code regressor, §3.2), ``pose`` (the GCE-Pose network, §3.3-3.5).
"""

from __future__ import annotations

import dataclasses
import re
from typing import Any, Literal

from gce.config.network import NetworkConfig, PoseLossConfig
from gce.config.schema import (
    AT_LEAST_ONE,
    NON_NEGATIVE,
    POSITIVE,
    PROBABILITY,
    Range,
    bounded,
    check_ranges,
    component_field,
)
from gce.config.stage_configs import PrototypesConfig, ShapeStage1Config, ShapeStage2Config

StageName = Literal["shape_stage1", "prototypes", "shape_stage2", "pose"]

STAGE_NAMES: tuple[StageName, ...] = ("shape_stage1", "prototypes", "shape_stage2", "pose")
"""The pipeline's stages, in the order they must run."""

_DEVICE_STRING = re.compile(r"^\s*(auto|-1|\d+\s*(,\s*\d+\s*)*,?)\s*$")


def check_devices(value: int | str | list[int]) -> str | None:
    """Return why ``trainer.devices`` is not something Lightning accepts, or None.

    Lightning takes a count (``>= 1``; ``-1`` for every device), a list of device indices, or
    a string of either (``"auto"``, ``"2"``, ``"0,1"``).
    """
    fix = "use a count >= 1, -1 (every device), a list of device indices such as [0, 1], or auto"
    if isinstance(value, int):
        return None if value >= 1 or value == -1 else f"{value} is out of range: {fix}."
    if isinstance(value, list):
        if not value or min(value) < 0 or len(set(value)) != len(value):
            return f"{value} is not a list of distinct device indices >= 0: {fix}."
        return None
    match = _DEVICE_STRING.match(value)
    if match is None or value.strip().strip(",") in {"0", ""}:
        return f"{value!r} is not a device count or list: {fix}."
    return None


PRECISIONS = (
    "32-true",
    "16-mixed",
    "bf16-mixed",
    "16-true",
    "bf16-true",
    "64-true",
    "transformer-engine",
    "transformer-engine-float16",
    "32",
    "16",
    "bf16",
    "64",
)
"""The precision strings Lightning's ``Trainer`` takes."""


def check_precision(value: str) -> str | None:
    """Return why ``trainer.precision`` is not a Lightning precision, or None."""
    if value in PRECISIONS:
        return None
    return f"{value!r} is not a Lightning precision; use one of {', '.join(PRECISIONS[:6])}."


def check_batch_limit(value: int | float | None) -> str | None:
    """Return why a ``limit_*_batches`` value is invalid: a count >= 0 or a fraction in [0, 1]."""
    if value is None or (isinstance(value, int) and value >= 0):
        return None
    if isinstance(value, float) and 0.0 <= value <= 1.0:
        return None
    return f"{value!r} is out of range: a batch count >= 0 or a fraction in [0, 1]."


@dataclasses.dataclass
class PathsConfig:
    """Where runs and artifacts go.

    Attributes:
        runs: Root of run directories (``<runs>/<recipe>/<stage>/<run-id>/``).
        artifacts: Content-addressed artifact store shared by all recipes and sweeps
            (default ``<runs>/artifacts``).
    """

    runs: str = "runs"
    artifacts: str | None = None


@dataclasses.dataclass
class TrackingConfig:
    """Experiment tracking: CSV always; wandb when switched on.

    Attributes:
        wandb: Log to Weights & Biases as well.
        mode: wandb mode; ``offline`` unless the recipe or ``WANDB_MODE`` says otherwise.
        project: wandb project.
        entity: wandb entity (team or user); None = the logged-in default.
        tags: Extra wandb tags.
    """

    wandb: bool = False
    mode: Literal["offline", "online", "disabled"] = "offline"
    project: str = "gce"
    entity: str | None = None
    tags: list[str] = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class TrainerConfig:
    """Lightning ``Trainer`` settings shared by the trained stages.

    Attributes:
        accelerator: ``cpu``, ``gpu``, ``auto``, ...
        devices: Device count or list, as Lightning takes it.
        strategy: Lightning strategy (``auto``, ``ddp``, ``ddp_spawn``, ...).
        num_nodes: Nodes for multi-node training.
        precision: Lightning precision string (``32-true``, ``bf16-mixed``, ...).
        sync_batchnorm: Convert BatchNorm to SyncBatchNorm under DDP.
        deterministic: Ask torch for deterministic algorithms.
        log_every_n_steps: Logging interval.
        limit_train_batches: Fraction or count of training batches per epoch (debugging).
        limit_val_batches: Fraction or count of validation batches (debugging).
        num_sanity_val_steps: Validation steps run before training.
        enable_progress_bar: Show the rich progress bar.
        compile: ``torch.compile`` the pose network's dense blocks (detector, GAFA blocks, NOCS
            predictor, reconstructor, pose head) before training; the point sampling stays
            eager. Measured in ``gce bench --measures compile`` (docs/performance.md).
        threads: torch intra-op threads of every trained stage (``torch.set_num_threads``);
            0 leaves torch's default (one per core). Fixed in a recipe rather than tuned at
            run time: the thread count changes float results and so exact resumption
            (docs/performance.md#threads).
    """

    accelerator: str = "auto"
    devices: int | str | list[int] = dataclasses.field(
        default="auto", metadata={"check": check_devices}
    )
    strategy: str = "auto"
    num_nodes: int = bounded(1, AT_LEAST_ONE)
    precision: str = dataclasses.field(default="32-true", metadata={"check": check_precision})
    sync_batchnorm: bool = False
    deterministic: bool = False
    log_every_n_steps: int = bounded(10, AT_LEAST_ONE)
    limit_train_batches: int | float | None = dataclasses.field(
        default=None, metadata={"check": check_batch_limit}
    )
    limit_val_batches: int | float | None = dataclasses.field(
        default=None, metadata={"check": check_batch_limit}
    )
    num_sanity_val_steps: int = bounded(0, Range(0, also=(-1,), note="-1: every validation batch"))
    enable_progress_bar: bool = True
    compile: bool = False
    threads: int = bounded(0, NON_NEGATIVE)


@dataclasses.dataclass
class EvaluationConfig:
    """The evaluation protocol used by validation, test and ``gce evaluate``.

    Attributes:
        protocol: Protocol table (class names, symmetric classes, handle visibility, grid).
        iou: 3D IoU variant: ``legacy`` (published numbers), ``corrected``, or ``both``.
        degrees: Rotation thresholds in degrees (None = the protocol's default grid).
        shifts_cm: Translation thresholds in cm (None = the protocol's default grid).
        iou_thresholds: IoU thresholds (None = the protocol's default grid).
    """

    protocol: Literal["nocs", "housecat6d"] = "housecat6d"
    iou: Literal["legacy", "corrected", "both"] = "legacy"
    degrees: list[float] | None = bounded(None, NON_NEGATIVE)
    shifts_cm: list[float] | None = bounded(None, NON_NEGATIVE)
    iou_thresholds: list[float] | None = bounded(None, PROBABILITY)


@dataclasses.dataclass
class OptimizerConfig:
    """Adam + CyclicLR ``triangular2`` of the pose stage (paper §4.1).

    See docs/reference-behaviour.md#learning-rate-cycle.

    Attributes:
        base_lr: Lowest learning rate of the cycle (2e-5).
        max_lr: Highest learning rate of the cycle (5e-4).
        cycles: Full cycles over the run; the half-cycle is total steps / (2 * cycles)
            (AG-Pose: 3 cycles, 14,250-iteration half-cycles at 150 HouseCat6D epochs).
        weight_decay: Adam weight decay (0).
    """

    base_lr: float = bounded(2e-5, POSITIVE)
    max_lr: float = bounded(5e-4, POSITIVE)
    cycles: int = bounded(3, AT_LEAST_ONE)
    weight_decay: float = bounded(0.0, NON_NEGATIVE)


@dataclasses.dataclass
class PoseConfig:
    """The pose stage (paper §3.3-3.5): the network's components and its training budget.

    Attributes:
        seed: The stage's own seed.
        image_encoder: Image encoder node (``gce.encoders``), e.g. ``dinov2_vits14``.
        observation_tokens: Token type of the observation's image features (paper appendix:
            ``value``; AG-Pose: ``prenorm``).
        point_encoder: Point encoder node (``gce.encoders``), e.g. ``pointnet2_msg``.
        prior: Global-context prior node (``gce.priors``), a Table 2 row.
        fusion: Fusion node (``gce.fusions``): ``gce_key``, ``gce_value`` or ``none``.
        network: Widths and counts of the keypoint core (M = 96, C = 256, ...).
        loss: Loss variant, weights and thresholds (paper: λ = 2, 2, 15, 0.3, 0.3).
        optimizer: Learning-rate schedule.
        epochs: Training epochs (HouseCat6D: 150; REAL275: 30).
        steps_per_epoch: Optimiser steps per epoch (REAL275: 4,000); None = one pass over the
            training images, one random instance each (HouseCat6D).
        checkpoint_every_n_epochs: Keep a checkpoint every n epochs besides ``last.ckpt``.
        val_every_n_epochs: Validate every n epochs (Lightning's ``check_val_every_n_epoch``);
            the test split is scored after the last epoch regardless.
    """

    seed: int = bounded(0, NON_NEGATIVE)
    image_encoder: Any = component_field("gce.encoders", {"name": "dinov2_vits14"})
    observation_tokens: str | None = "value"
    point_encoder: Any = component_field("gce.encoders", {"name": "pointnet2_msg"})
    prior: Any = component_field("gce.priors", {"name": "instance_semantic"})
    fusion: Any = component_field("gce.fusions", {"name": "gce_key"})
    network: NetworkConfig = dataclasses.field(default_factory=NetworkConfig)
    loss: PoseLossConfig = dataclasses.field(default_factory=PoseLossConfig)
    optimizer: OptimizerConfig = dataclasses.field(default_factory=OptimizerConfig)
    epochs: int = bounded(150, NON_NEGATIVE)
    steps_per_epoch: int | None = bounded(None, AT_LEAST_ONE)
    checkpoint_every_n_epochs: int | None = bounded(10, AT_LEAST_ONE)
    val_every_n_epochs: int = bounded(1, AT_LEAST_ONE)

    def __post_init__(self) -> None:
        check_ranges(self)


@dataclasses.dataclass
class Recipe:
    """A whole recipe: which stages run, on which data, with which components.

    Attributes:
        name: Recipe name (default: the file's stem); names run directories.
        description: One line shown in tables and run logs.
        plugins: Third-party distributions to enable when ``GCE_PLUGINS_AUTOLOAD=0``.
        seed: Global seed (each stage also has its own).
        stages: Stages to run, in pipeline order.
        paths: Run and artifact locations.
        tracking: CSV / wandb tracking.
        trainer: Lightning Trainer settings.
        data: Dataset node (``gce.datasets``).
        evaluation: Evaluation protocol.
        shape_stage1: Stage-1 settings (deep linear shape model).
        prototypes: Semantic prototype settings.
        shape_stage2: Stage-2 settings (shape-code regressor).
        pose: Pose-stage settings.
    """

    name: str
    description: str = ""
    plugins: list[str] = dataclasses.field(default_factory=list)
    seed: int = bounded(0, NON_NEGATIVE)
    stages: list[StageName] = dataclasses.field(default_factory=lambda: list(STAGE_NAMES))
    paths: PathsConfig = dataclasses.field(default_factory=PathsConfig)
    tracking: TrackingConfig = dataclasses.field(default_factory=TrackingConfig)
    trainer: TrainerConfig = dataclasses.field(default_factory=TrainerConfig)
    data: Any = component_field("gce.datasets", None)
    evaluation: EvaluationConfig = dataclasses.field(default_factory=EvaluationConfig)
    shape_stage1: ShapeStage1Config | None = None
    prototypes: PrototypesConfig | None = None
    shape_stage2: ShapeStage2Config | None = None
    pose: PoseConfig | None = None

    def __post_init__(self) -> None:
        order = [STAGE_NAMES.index(stage) for stage in self.stages]
        if order != sorted(order) or len(set(order)) != len(order):
            raise ValueError(
                f"stages must be distinct and in pipeline order {list(STAGE_NAMES)}, got "
                f"{self.stages}"
            )
