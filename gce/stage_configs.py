"""Recipe sections of the shape stages, importable without Lightning (paper §3.2, appendix).

The LightningModules in :mod:`gce.tasks` take these as their configs; the recipe skeleton
(:mod:`gce.recipe_schema`) validates the ``shape_stage1`` / ``shape_stage2`` / ``prototypes``
sections against them.
"""

from __future__ import annotations

import dataclasses
from typing import Literal


@dataclasses.dataclass
class ShapeStage1Config:
    """The ``shape_stage1`` recipe section (paper §3.2 and appendix; ssr-spec §5.2).

    Attributes:
        num_points: I, points of each prototype (paper: 1024).
        num_basis: D, deformation basis vectors per category (paper: 5).
        basis: ``pointwise`` free D × I × 3 vectors (paper appendix) or ``parametric``
            (Loiseau's per-point MLP fields, ssr-spec §1.3).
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
            plateau counter (ssr-spec §5.2: 1e-4 to 1e-3).
        plateau_patience: Epochs without such an improvement that end a phase (Loiseau: 10).
        phase_max_epochs: Per-phase epoch cap (ssr-spec §5.2: 100; 0 disables it). With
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
            (ssr-spec §5.1: ~10k).
        batch_size: Clouds per batch (ssr-spec: min(128, instances)).
    """

    num_points: int = 1024
    num_basis: int = 5
    basis: Literal["pointwise", "parametric"] = "pointwise"
    parametric_hidden: tuple[int, ...] = (128, 128, 128)
    scale_parametrisation: Literal["exp", "softplus"] = "exp"
    prototype_init: Literal["kmeans++", "medoid", "random"] = "kmeans++"
    kmeans_iterations: int = 5
    lr: float = 1e-3
    code_lr: float | None = None
    epochs: int = 1000
    scale_phase: bool = True
    plateau_tolerance: float = 1e-3
    plateau_patience: int = 10
    phase_max_epochs: int = 100
    phase_min_epochs: int = 1
    code_init_std: float = 1.0
    code_regularisation: float = 0.0
    basis_normalisation: Literal["unit_rms", "none"] = "unit_rms"
    fold_mean_code: bool = False
    fold_mean_scale: bool = True
    seed: int = 0
    cloud_points: int | None = None
    dense_points: int = 10000
    batch_size: int = 128
