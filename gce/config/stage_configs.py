"""Recipe sections of the shape stages, importable without Lightning (paper §3.2, appendix).

The LightningModules in :mod:`gce.tasks` take these as their configs; the recipe skeleton
(:mod:`gce.config.recipe_schema`) validates the ``shape_stage1`` / ``shape_stage2`` / ``prototypes``
sections against them.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Literal

from gce.config.schema import (
    AT_LEAST_ONE,
    NON_NEGATIVE,
    POSITIVE,
    PROBABILITY,
    Range,
    bounded,
    component_field,
)
from gce.devices import device_name_problem


@dataclasses.dataclass
class ShapeStage1Config:
    """The ``shape_stage1`` recipe section (paper §3.2 and appendix).

    See docs/reference-behaviour.md#stage-1-curriculum.

    Attributes:
        num_points: I, points of each prototype (paper: 1024).
        num_basis: D, deformation basis vectors per category (paper: 5).
        basis: ``pointwise`` free D × I × 3 vectors (paper appendix) or ``parametric``
            (deep-linear-shapes' per-point MLP fields, ``dlm/models/linearshapemodel.py``).
        parametric_hidden: Hidden widths of the parametric fields (Loiseau: 128, 128, 128).
        scale_parametrisation: Positive parametrisation of the anisotropic scale, ``exp`` or
            ``softplus`` (both give s = 1 at raw 0).
        prototype_init: ``kmeans++`` over the category's pooled training points (the paper),
            ``medoid`` (chamfer medoid shape) or ``random`` (a seeded random training shape).
        kmeans_iterations: Lloyd iterations after k-means++ seeding.
        lr: Adam learning rate (paper: 1e-3).
        code_lr: Adam learning rate of the per-instance codes (``None``: ``lr``).
        epochs: Training epochs (paper: 1000; the pipeline passes it to the Trainer).
        scale_phase: Give the scale its own curriculum phase before the basis (otherwise it
            switches on with basis_1).
        plateau_tolerance: Relative improvement over the best epoch loss that resets the
            plateau counter (1e-4 to 1e-3, docs/reference-behaviour.md#stage-1-curriculum).
        plateau_patience: Epochs without such an improvement that end a phase (Loiseau: 10).
        phase_max_epochs: Per-phase epoch cap (about 100; 0 disables it). With
            fewer instances than the batch size an epoch is one step, so the plateau and the
            cap count steps: consider a larger cap for small datasets.
        phase_min_epochs: Epochs a phase lasts at least before a plateau may end it.
        code_init_std: Standard deviation of the initial codes a (the basis starts at 0, so
            random codes give it a gradient at activation).
        code_regularisation: Weight of the mean squared active code (0: none, as Loiseau).
        basis_normalisation: At export, ``unit_rms`` rescales every basis vector to unit RMS
            point norm and the codes inversely (exact; fixes the a·v gauge for stage 2's L1),
            ``none`` keeps the trained values.
        fold_mean_code: At export, fold each category's mean code into its prototype.
        fold_mean_scale: At export, fold each category's per-axis geometric mean scale into
            its prototype and basis (exact; scales then have geometric mean 1 and the
            prototype has the category's mean size).
        seed: Seed of the code initialisation and of the prototype initialisation.
        cloud_points: Points per complete training cloud (None: ``num_points``).
        dense_points: Area-weighted surface samples the clouds are drawn from by FPS
            (paper appendix: ~10k).
        batch_size: Clouds per batch (deep-linear-shapes: min(128, instances)).
    """

    num_points: int = bounded(1024, AT_LEAST_ONE)
    num_basis: int = bounded(5, AT_LEAST_ONE)
    basis: Literal["pointwise", "parametric"] = "pointwise"
    parametric_hidden: tuple[int, ...] = bounded((128, 128, 128), AT_LEAST_ONE)
    scale_parametrisation: Literal["exp", "softplus"] = "exp"
    prototype_init: Literal["kmeans++", "medoid", "random"] = "kmeans++"
    kmeans_iterations: int = bounded(5, NON_NEGATIVE)
    lr: float = bounded(1e-3, POSITIVE)
    code_lr: float | None = bounded(None, POSITIVE)
    epochs: int = bounded(1000, NON_NEGATIVE)
    scale_phase: bool = True
    plateau_tolerance: float = bounded(1e-3, NON_NEGATIVE)
    plateau_patience: int = bounded(10, AT_LEAST_ONE)
    phase_max_epochs: int = bounded(100, NON_NEGATIVE)
    phase_min_epochs: int = bounded(1, NON_NEGATIVE)
    code_init_std: float = bounded(1.0, NON_NEGATIVE)
    code_regularisation: float = bounded(0.0, NON_NEGATIVE)
    basis_normalisation: Literal["unit_rms", "none"] = "unit_rms"
    fold_mean_code: bool = False
    fold_mean_scale: bool = True
    seed: int = bounded(0, NON_NEGATIVE)
    cloud_points: int | None = bounded(None, AT_LEAST_ONE)
    dense_points: int = bounded(10000, AT_LEAST_ONE)
    batch_size: int = bounded(128, AT_LEAST_ONE)


@dataclasses.dataclass
class ShapeStage2Config:
    """The ``shape_stage2`` recipe section: the shape-code regressor (paper §3.2, eq. 6-7).

    Stage 2 freezes stage 1's prototypes c^k and bases V^k and trains, per category, a
    PointNet++ encoder shared by a shape-code head D^k and a scale head S^k on the observed
    partial cloud (centred, metres, camera orientation), with
    ``L = λ_CD·CD(U, X) + λ_para·(λ1·|a − ā| + λ2·|s − s̄|)`` (paper appendix;
    docs/reference-behaviour.md#stage-2).

    Attributes:
        encoder: Point-encoder node (``gce.encoders``; paper: ``pointnet2_msg``) on the
            observed cloud; its radii are in metres.
        shared_encoder: One encoder for every category (an option) instead of one per
            category (the paper). The heads are per category either way.
        head_hidden: Hidden widths of each head after the max-pooled encoder feature
            (deep-linear-shapes ``dlm/models/decoders.py``: 256, 128).
        lambda_cd: λ_CD (paper: 1.0).
        lambda_para: λ_para (paper: 0.1).
        lambda_code: λ1, weight of |a − ā| (paper: 1.0).
        lambda_scale: λ2, weight of |s − s̄| (paper: 0.1).
        l1_reduction: Reduction of the L1 terms over their dimensions: ``mean`` (gce's default,
            docs/reference-behaviour.md#stage-2) or ``sum`` (eq. 6 read literally); always the mean
            over the batch.
        lr: Adam learning rate (paper: 1e-3).
        epochs: Training epochs (paper: 30).
        batch_size: Samples per training batch (capped at the number of training images).
        num_points: Observed points per sample (None: the data node's ``num_points``).
        augment_p: Probability of the training rotation (paper: 0.5).
        augment_rotation_deg: Half-range of each Euler angle of that rotation (paper: 20°).
        seed: The stage's seed (sampling, augmentation, initialisation).
    """

    encoder: Any = component_field("gce.encoders", {"name": "pointnet2_msg"})
    shared_encoder: bool = False
    head_hidden: tuple[int, ...] = bounded((256, 128), AT_LEAST_ONE)
    lambda_cd: float = bounded(1.0, NON_NEGATIVE)
    lambda_para: float = bounded(0.1, NON_NEGATIVE)
    lambda_code: float = bounded(1.0, NON_NEGATIVE)
    lambda_scale: float = bounded(0.1, NON_NEGATIVE)
    l1_reduction: Literal["mean", "sum"] = "mean"
    lr: float = bounded(1e-3, POSITIVE)
    epochs: int = bounded(30, NON_NEGATIVE)
    batch_size: int = bounded(32, AT_LEAST_ONE)
    num_points: int | None = bounded(None, AT_LEAST_ONE)
    augment_p: float = bounded(0.5, PROBABILITY)
    augment_rotation_deg: float = bounded(20.0, (0, 180))
    seed: int = bounded(0, NON_NEGATIVE)


@dataclasses.dataclass
class PrototypesConfig:
    """The ``prototypes`` recipe section: semantic prototypes c_sem (paper §3.2, appendix).

    Every training CAD model, normalised to unit box diagonal (the stage-1 NOCS frame), is
    rendered from 8 cube-corner cameras; the frozen image encoder's tokens are lifted to the
    exact ray hits, averaged over the ``knn`` nearest lifted points of each point of the
    instance's stage-1 reconstruction, then over the category's instances
    (docs/reference-behaviour.md#prototype-correspondence).

    Attributes:
        seed: The stage's seed (the computation itself is deterministic).
        image_encoder: Image encoder node (``gce.encoders``); ``None`` = the pose section's
            ``image_encoder`` (the same encoder as the observation branch).
        token_type: Token type the prototype is built from; ``None`` = the pose fusion's
            declared ``prototype_tokens`` (``gce_key`` -> ``key``, ``gce_value`` -> ``value``),
            or ``key`` (the paper's choice) for a fusion that declares none.
        image_size: Square render side in pixels, a multiple of the encoder's patch size
            (paper appendix: 224).
        fov_degrees: Field of view of the perspective cameras.
        camera_distance: ρ, camera distance from the origin in units of the box diagonal
            (1.2-2, docs/reference-behaviour.md#prototype-cameras). The default 1.3 with a 50° field
            of view keeps the
            bounding sphere (radius ≤ 0.5) inside the frame (asin(0.5 / 1.3) = 22.6° < 25°)
            while the object fills most of it.
        light_position: Point light position in the normalised object frame; ``None`` puts
            it at each camera centre (a headlight).
        ambient: Ambient shading weight (PyTorch3D default 0.5).
        diffuse: Lambertian weight (0.3).
        specular: Blinn-Phong weight (0.2).
        albedo: ``untextured`` (uniform grey, the paper: "each object instance without
            texture"), ``parts`` (a fixed colour per part id, from the mesh's ``.parts.npy``)
            or ``texture`` (the mesh's own face / vertex colours).
        background: RGB (0..255) of pixels no ray hits.
        knn: k, lifted features averaged onto each reconstruction point (paper: 200).
        normalise: ℓ2-normalise features per point ``before`` or ``after`` the instance
            average, or ``none`` (the paper: plain means).
        device: Torch device the encoder runs on (not part of the artifact hash).
        views_per_batch: Renders per encoder batch (memory only; not hashed).
        visualise: Write the PCA colour PLY / PNG per category into ``viz/`` (not hashed).
    """

    seed: int = bounded(0, NON_NEGATIVE)
    image_encoder: Any = component_field("gce.encoders", None)
    token_type: str | None = None
    image_size: int = bounded(224, AT_LEAST_ONE)
    fov_degrees: float = bounded(50.0, Range(0, 180, low_open=True, high_open=True))
    camera_distance: float = bounded(1.3, POSITIVE)
    light_position: tuple[float, ...] | None = None
    ambient: float = bounded(0.5, NON_NEGATIVE)
    diffuse: float = bounded(0.3, NON_NEGATIVE)
    specular: float = bounded(0.2, NON_NEGATIVE)
    albedo: Literal["untextured", "parts", "texture"] = "untextured"
    background: tuple[int, ...] = bounded((255, 255, 255), (0, 255))
    knn: int = bounded(200, AT_LEAST_ONE)
    normalise: Literal["none", "before", "after"] = "none"
    device: str = dataclasses.field(default="cpu", metadata={"check": device_name_problem})
    views_per_batch: int = bounded(8, AT_LEAST_ONE)
    visualise: bool = True

    UNHASHED: ClassVar[tuple[str, ...]] = ("device", "views_per_batch", "visualise")
    """Fields that do not change c_sem (left out of the artifact hash)."""
