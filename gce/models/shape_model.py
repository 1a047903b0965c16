"""The deep linear shape model of GCE-Pose (paper §3.2 eq. 4, appendix).

For every category k the model holds a prototype ``c^k`` (I × 3), D deformation basis vectors
``v^k`` (D × I × 3) and, through the codes given to :meth:`DeepLinearShapeModel.forward`, an
instance's shape parameters ``a`` (D) and anisotropic scale ``s`` (3):

    U = s ⊙ (c + Σ_{i ≤ D_act} a_i v_i)

Row i of U is always prototype point i moved, so point-index-aligned features (the semantic
prototype ``c_sem``, I × C) attach to any reconstruction (:meth:`set_features`).

- Basis: **point-wise free vectors (D × I × 3), as the paper's appendix states** (the
  default, initialised at zero so activating one leaves U unchanged); Loiseau's parametric
  fields ``v_d = f_d(c)`` (a per-point MLP 3→128→128→128→3 per basis, last layer N(0, 0.01²),
  deep-linear-shapes ``dlm/models/linearshapemodel.py``) are the ``basis="parametric"`` option.
- Scale: a positive parametrisation of a raw value ``r`` (``exp``: s = exp(r); ``softplus``:
  s = softplus(r + log(e − 1))); both give s = 1 at r = 0. No translation (inputs are centred).
- Curriculum state (:mod:`gce.models.shape_curriculum`): per category, whether the scale is active
  and how many basis
  vectors are (the first ``D_act``). An inactive scale is 1 and an inactive basis vector
  contributes nothing, so neither receives a gradient. The prototype is always trained.
- :class:`InstanceCodes`: the per-instance codes ``(a, r)`` of stage 1 as learnable
  embeddings (an auto-decoder, docs/reference-behaviour.md#per-instance-codes).
- :func:`normalise_basis`, :func:`fold_mean_code` and :func:`fold_mean_scale`: exact
  reparametrisations (U does not change) that fix the gauge freedoms ``a/α · αv`` and
  ``s/m ⊙ (m ⊙ c + Σ a m ⊙ v)`` before the codes become stage-2 targets.
"""

from __future__ import annotations

import itertools
import math

import torch
from torch import Tensor, nn

__all__ = [
    "SCALE_PARAMETRISATIONS",
    "DeepLinearShapeModel",
    "InstanceCodes",
    "ParametricFields",
    "fold_mean_code",
    "fold_mean_scale",
    "normalise_basis",
    "raw_from_scale",
    "scale_from_raw",
]

SCALE_PARAMETRISATIONS = ("exp", "softplus")
_SOFTPLUS_SHIFT = math.log(math.e - 1.0)  # softplus(0 + shift) = 1


def scale_from_raw(raw: Tensor, parametrisation: str) -> Tensor:
    """The positive scale ``s`` of a raw parameter (``s = 1`` at ``raw = 0``)."""
    if parametrisation == "exp":
        return raw.exp()
    if parametrisation == "softplus":
        return nn.functional.softplus(raw + _SOFTPLUS_SHIFT)
    raise ValueError(
        f"scale parametrisation must be one of {SCALE_PARAMETRISATIONS}, got {parametrisation!r}"
    )


def raw_from_scale(scale: Tensor, parametrisation: str) -> Tensor:
    """Inverse of :func:`scale_from_raw` (``scale`` must be positive)."""
    if parametrisation == "exp":
        return scale.log()
    if parametrisation == "softplus":
        return scale + torch.log(-torch.expm1(-scale)) - _SOFTPLUS_SHIFT
    raise ValueError(
        f"scale parametrisation must be one of {SCALE_PARAMETRISATIONS}, got {parametrisation!r}"
    )


class ParametricFields(nn.Module):
    """Loiseau's parametric deformation fields ``v_d = f_d(c)``, one MLP per (category, basis).

    Each ``f_d`` is a per-point MLP (ReLU between layers, none after the last) whose last
    layer starts as N(0, std²) so ``v_d ≈ 0`` at the start (as in deep-linear-shapes). The K × D
    MLPs are
    evaluated together with batched weights.

    Args:
        num_categories: K.
        num_basis: D.
        hidden: Hidden widths (Loiseau: 128, 128, 128).
        last_init_std: Standard deviation of the last layer's initial weights and bias.
    """

    def __init__(
        self,
        num_categories: int,
        num_basis: int,
        hidden: tuple[int, ...] = (128, 128, 128),
        last_init_std: float = 0.01,
    ) -> None:
        super().__init__()
        widths = [3, *hidden, 3]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for layer, (fan_in, fan_out) in enumerate(itertools.pairwise(widths)):
            weight = torch.empty(num_categories, num_basis, fan_in, fan_out)
            bias = torch.empty(num_categories, num_basis, fan_out)
            if layer == len(widths) - 2:
                nn.init.normal_(weight, 0.0, last_init_std)
                nn.init.normal_(bias, 0.0, last_init_std)
            else:  # PyTorch's default Linear initialisation range
                bound = 1.0 / math.sqrt(fan_in)
                nn.init.uniform_(weight, -bound, bound)
                nn.init.uniform_(bias, -bound, bound)
            self.weights.append(nn.Parameter(weight))
            self.biases.append(nn.Parameter(bias))

    def forward(self, prototypes: Tensor) -> Tensor:
        """Basis ``(K, D, I, 3)`` evaluated at the prototype points ``(K, I, 3)``."""
        hidden = torch.einsum("kic,kdco->kdio", prototypes, self.weights[0])
        hidden = hidden + self.biases[0].unsqueeze(2)
        for weight, bias in zip(self.weights[1:], self.biases[1:], strict=True):
            hidden = torch.einsum("kdic,kdco->kdio", hidden.relu(), weight) + bias.unsqueeze(2)
        return hidden


class DeepLinearShapeModel(nn.Module):
    """Per-category deep linear shape model U = s ⊙ (c + Σ a_i v_i) (paper eq. 4).

    Args:
        num_categories: K, the number of categories (one prototype each).
        num_points: I, points of a prototype (paper: 1024).
        num_basis: D, deformation basis vectors per category (paper: 5).
        basis: ``pointwise`` (free D × I × 3 vectors, the paper's appendix) or ``parametric``
            (Loiseau's fields, :class:`ParametricFields`).
        scale_parametrisation: ``exp`` or ``softplus`` (see :func:`scale_from_raw`).
        parametric_hidden: Hidden widths of the parametric fields.
        parametric_init_std: Initial std of the parametric fields' last layer.

    Attributes:
        prototypes: ``(K, I, 3)`` learnable prototypes c^k.
        basis_vectors: ``(K, D, I, 3)`` learnable point-wise basis (``pointwise`` only).
        fields: The parametric fields (``parametric`` only).
        scale_active: ``(K,)`` bool buffer, the curriculum's scale switch.
        active_basis: ``(K,)`` int64 buffer, the curriculum's D_act per category.
        features: ``(K, I, C)`` point-index-aligned features (``None`` until set).
    """

    def __init__(
        self,
        num_categories: int,
        num_points: int = 1024,
        num_basis: int = 5,
        basis: str = "pointwise",
        scale_parametrisation: str = "exp",
        parametric_hidden: tuple[int, ...] = (128, 128, 128),
        parametric_init_std: float = 0.01,
    ) -> None:
        super().__init__()
        if basis not in ("pointwise", "parametric"):
            raise ValueError(f"basis must be 'pointwise' or 'parametric', got {basis!r}")
        if scale_parametrisation not in SCALE_PARAMETRISATIONS:
            raise ValueError(
                f"scale parametrisation must be one of {SCALE_PARAMETRISATIONS}, got "
                f"{scale_parametrisation!r}"
            )
        self.num_categories, self.num_points, self.num_basis = num_categories, num_points, num_basis
        self.basis_kind, self.scale_parametrisation = basis, scale_parametrisation
        self.prototypes = nn.Parameter(torch.zeros(num_categories, num_points, 3))
        self.basis_vectors: nn.Parameter | None = None
        self.fields: ParametricFields | None = None
        if basis == "pointwise":
            self.basis_vectors = nn.Parameter(torch.zeros(num_categories, num_basis, num_points, 3))
        else:
            self.fields = ParametricFields(
                num_categories, num_basis, parametric_hidden, parametric_init_std
            )
        self.scale_active: Tensor
        self.active_basis: Tensor
        self.register_buffer("scale_active", torch.zeros(num_categories, dtype=torch.bool))
        self.register_buffer("active_basis", torch.zeros(num_categories, dtype=torch.int64))
        self.features: Tensor | None
        self.register_buffer("features", None)

    # --- curriculum state -------------------------------------------------------------------
    def set_phase(self, category: int, scale: bool, num_active_basis: int) -> None:
        """Set category ``category``'s curriculum state (scale switch and D_act)."""
        if not 0 <= num_active_basis <= self.num_basis:
            raise ValueError(f"num_active_basis must be in [0, {self.num_basis}]")
        self.scale_active[category] = scale
        self.active_basis[category] = num_active_basis

    def activate_all(self) -> None:
        """Activate the scale and every basis vector of every category (the trained model)."""
        self.scale_active.fill_(True)
        self.active_basis.fill_(self.num_basis)

    # --- the model ---------------------------------------------------------------------------
    def basis(self) -> Tensor:
        """The basis vectors ``(K, D, I, 3)`` (parametric fields evaluated at the prototypes)."""
        if self.basis_vectors is not None:
            return self.basis_vectors
        assert self.fields is not None
        return self.fields(self.prototypes)

    def scale(self, raw: Tensor) -> Tensor:
        """The positive scale of raw scale parameters (any shape ending in 3)."""
        return scale_from_raw(raw, self.scale_parametrisation)

    def forward(self, category: Tensor, codes: Tensor, scale: Tensor | None = None) -> Tensor:
        """Reconstruct shapes from their codes: U = s ⊙ (c + Σ_{i ≤ D_act} a_i v_i).

        Args:
            category: ``(B,)`` int64 category ids.
            codes: ``(B, D)`` shape parameters a (entries beyond the category's D_act are
                ignored and get no gradient).
            scale: ``(B, 3)`` positive scales s (already through the parametrisation, see
                :meth:`scale`), or ``None`` for s = 1. Ignored where the scale is inactive.

        Returns:
            ``(B, I, 3)`` points, row i = prototype point i deformed.
        """
        active = torch.arange(self.num_basis, device=codes.device) < self.active_basis[
            category
        ].unsqueeze(1)
        codes = codes * active.to(codes.dtype)
        # index_select, not ``basis[category]``: on CPU the backward of advanced indexing
        # (index_put_ with accumulate) sums a category's repeated rows in a thread-dependent
        # order, so two runs at two threads drift apart; index_select's backward does not.
        basis = self.basis().index_select(0, category)  # (B, D, I, 3)
        prototypes = self.prototypes.index_select(0, category)
        points = prototypes + torch.einsum("bd,bdic->bic", codes, basis)
        if scale is not None:
            ones = torch.ones_like(scale)
            scale = torch.where(self.scale_active[category].unsqueeze(1), scale, ones)
            points = points * scale.unsqueeze(1)
        return points

    # --- point-aligned features --------------------------------------------------------------
    def set_features(self, features: Tensor) -> None:
        """Attach point-index-aligned features ``(K, I, C)`` (e.g. the semantic prototype)."""
        if features.shape[:2] != (self.num_categories, self.num_points):
            raise ValueError(
                f"features must be ({self.num_categories}, {self.num_points}, C), got "
                f"{tuple(features.shape)}"
            )
        self.features = features.to(self.prototypes.device)

    def point_features(self, category: Tensor) -> Tensor:
        """The attached features of each sample's category, ``(B, I, C)``."""
        if self.features is None:
            raise RuntimeError("no features attached; call set_features first")
        return self.features[category]


class InstanceCodes(nn.Module):
    """Learnable per-instance codes (a, raw scale) of stage 1 (an auto-decoder table).

    ``a`` starts as N(0, ``init_std``²), so a newly activated basis vector (zero at
    activation) receives a gradient at once; the raw scale starts at 0 (s = 1).

    Args:
        num_instances: Rows of the table (the training instances, table order).
        num_basis: D.
        init_std: Standard deviation of the initial codes a.
        seed: Seed of the initial codes.
    """

    def __init__(self, num_instances: int, num_basis: int, init_std: float = 1.0, seed: int = 0):
        super().__init__()
        generator = torch.Generator().manual_seed(seed)
        self.codes = nn.Parameter(
            torch.randn(num_instances, num_basis, generator=generator) * init_std
        )
        self.raw_scale = nn.Parameter(torch.zeros(num_instances, 3))

    def forward(self, index: Tensor) -> tuple[Tensor, Tensor]:
        """``(a (B, D), raw scale (B, 3))`` of the instances ``index (B,)``."""
        # index_select for a repeatable backward (see DeepLinearShapeModel.forward)
        return self.codes.index_select(0, index), self.raw_scale.index_select(0, index)


def normalise_basis(basis: Tensor, codes: Tensor, eps: float = 1e-12) -> tuple[Tensor, Tensor]:
    """Rescale each basis vector to unit RMS point norm, the codes by the inverse.

    ``v_d ← v_d / ρ_d``, ``a_d ← a_d · ρ_d`` with ``ρ_d = sqrt(mean_i ‖v_d(i)‖²)``; U is
    unchanged. A zero basis vector is left as it is.

    Args:
        basis: ``(D, I, 3)`` one category's basis.
        codes: ``(J, D)`` that category's instance codes.
        eps: RMS below which a basis vector counts as zero.

    Returns:
        ``(basis, codes)`` reparametrised.
    """
    rms = basis.pow(2).sum(-1).mean(-1).sqrt()  # (D,)
    rms = torch.where(rms > eps, rms, torch.ones_like(rms))
    return basis / rms[:, None, None], codes * rms


def fold_mean_code(prototype: Tensor, basis: Tensor, codes: Tensor) -> tuple[Tensor, Tensor]:
    """Fold the mean code into the prototype; U is unchanged.

    ``c ← c + Σ_d mean(a_d) v_d``, ``a ← a − mean(a)``.

    Args:
        prototype: ``(I, 3)``.
        basis: ``(D, I, 3)``.
        codes: ``(J, D)``.

    Returns:
        ``(prototype, codes)`` reparametrised.
    """
    mean = codes.mean(0)
    return prototype + torch.einsum("d,dic->ic", mean, basis), codes - mean


def fold_mean_scale(
    prototype: Tensor, basis: Tensor, scale: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Fold the per-axis geometric mean scale into the prototype and basis; U is unchanged.

    ``m = exp(mean_j log s_j)`` (per axis), ``c ← m ⊙ c``, ``v_d ← m ⊙ v_d``, ``s ← s / m``,
    so the category's scales have geometric mean 1 and ``c`` has the category's mean size.

    Args:
        prototype: ``(I, 3)``.
        basis: ``(D, I, 3)``.
        scale: ``(J, 3)`` positive scales.

    Returns:
        ``(prototype, basis, scale)`` reparametrised.
    """
    mean = scale.log().mean(0).exp()
    return prototype * mean, basis * mean, scale / mean
