"""The stage-2 shape-code regressor: partial observed cloud → (a, s) (paper §3.2, appendix).

Per category k a PointNet++ encoder (``pointnet2_msg``) is shared by the shape-code head D^k
(→ a ∈ R^D) and the scale head S^k (→ s ∈ R³, positive), as the paper's appendix states
("Both networks share a PointNet++-based encoder"); one encoder shared by every category is an
option (:attr:`ShapeRegressor.shared_encoder`). The per-point encoder features are max-pooled
into one global feature; each head is an MLP ``C → hidden… → out`` whose weights are selected
by the category index (all categories' heads are stacked tensors, so a mixed batch is one
batched matmul).

The last layer of both heads starts at zero, so an untrained regressor predicts a = 0 and
s = 1: the reconstruction ``U = s ⊙ (c + Σ a_d v_d)`` starts at the prototype c^k, the
mean-shape baseline stage 2 must beat.

Input: the observed partial cloud **centred, in metres, in camera orientation** (never
canonicalised with a GT rotation, which test time does not have). Output frame: that of the
stage-1 model the codes index (NOCS-normalised canonical by default).

Under DDP with per-category encoders a batch may leave some encoders unused: run with
``find_unused_parameters`` or the shared encoder.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, cast

import torch
from torch import Tensor, nn

from gce.models.encoders.sampling import SamplingPlan
from gce.models.shape_model import SCALE_PARAMETRISATIONS, scale_from_raw

if TYPE_CHECKING:
    from gce.models.interfaces import PointEncoder

__all__ = ["CategoryLinear", "ShapeRegressor"]


class CategoryLinear(nn.Module):
    """K independent linear layers; each sample uses the one of its category.

    Args:
        num_categories: K.
        in_features: Input width.
        out_features: Output width.
        zero: Start with zero weights and bias (the heads' last layers).
    """

    def __init__(
        self, num_categories: int, in_features: int, out_features: int, zero: bool = False
    ) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(num_categories, out_features, in_features))
        self.bias = nn.Parameter(torch.empty(num_categories, out_features))
        if zero:
            nn.init.zeros_(self.weight)
            nn.init.zeros_(self.bias)
        else:  # nn.Linear's default initialisation, per category
            bound = 1.0 / math.sqrt(in_features)
            nn.init.uniform_(self.weight, -bound, bound)
            nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: Tensor, category: Tensor) -> Tensor:
        """``(B, in)``, ``(B,)`` → ``(B, out)``."""
        # index_select for a backward that repeats at any thread count (advanced indexing's
        # CPU backward sums repeated categories in a thread-dependent order)
        weight = self.weight.index_select(0, category)
        return torch.einsum("bi,boi->bo", x, weight) + self.bias.index_select(0, category)


class _CategoryMLP(nn.Module):
    def __init__(self, num_categories: int, widths: Sequence[int]) -> None:
        super().__init__()
        pairs = list(itertools.pairwise(widths))
        self.layers = nn.ModuleList(
            CategoryLinear(num_categories, a, b, zero=j == len(pairs) - 1)
            for j, (a, b) in enumerate(pairs)
        )

    def forward(self, x: Tensor, category: Tensor) -> Tensor:
        for j, layer in enumerate(self.layers):
            x = layer(x, category)
            if j < len(self.layers) - 1:
                x = torch.relu(x)
        return x


class ShapeRegressor(nn.Module):
    """Stage-2 regressor: encoder(s) + per-category code and scale heads.

    Args:
        encoder_factory: Builds one point encoder (a :class:`~gce.models.interfaces.
            PointEncoder`: ``(B, N, 3), None → (B, N, out_dim)``); called once when
            ``shared_encoder`` and once per category otherwise.
        num_categories: K.
        num_basis: D, codes per category (stage 1's basis size).
        head_hidden: Hidden widths of each head.
        scale_parametrisation: How the scale head's raw output maps to s (stage 1's:
            ``exp`` or ``softplus``; raw 0 ↦ 1).
        shared_encoder: One encoder for all categories instead of one per category.
    """

    def __init__(
        self,
        encoder_factory: Callable[[], nn.Module],
        num_categories: int,
        num_basis: int,
        head_hidden: Sequence[int] = (256, 128),
        scale_parametrisation: str = "exp",
        shared_encoder: bool = False,
    ) -> None:
        super().__init__()
        if scale_parametrisation not in SCALE_PARAMETRISATIONS:
            raise ValueError(
                f"scale_parametrisation must be one of {SCALE_PARAMETRISATIONS}, got "
                f"{scale_parametrisation!r}"
            )
        if num_categories < 1 or num_basis < 0:
            raise ValueError(f"need K >= 1 and D >= 0, got K={num_categories}, D={num_basis}")
        self.num_categories, self.num_basis = num_categories, num_basis
        self.scale_parametrisation, self.shared_encoder = scale_parametrisation, shared_encoder
        count = 1 if shared_encoder else num_categories
        self.encoders = nn.ModuleList(encoder_factory() for _ in range(count))
        width = self.feature_width = int(cast("PointEncoder", self.encoders[0]).out_dim)
        self.code_head = _CategoryMLP(num_categories, [width, *head_hidden, num_basis])
        self.scale_head = _CategoryMLP(num_categories, [width, *head_hidden, 3])

    def encode(self, points: Tensor, category: Tensor) -> Tensor:
        """Max-pooled global feature ``(B, C)`` of each cloud, by its category's encoder."""
        if self.shared_encoder:
            return self.encoders[0](points, None).amax(dim=1)
        width = self.feature_width
        feature = points.new_zeros(points.shape[0], width)
        plan = self._batch_sampling(points)
        for k in torch.unique(category).tolist():
            rows = (category == k).nonzero(as_tuple=True)[0]
            if plan is None:
                encoded = self.encoders[k](points[rows], None)
            else:
                encoded = self.encoders[k](points[rows], None, plan=plan.rows(rows))
            feature = feature.index_copy(0, rows, encoded.amax(1))
        return feature

    def _batch_sampling(self, points: Tensor) -> SamplingPlan | None:
        """One sampling of the whole batch when every category's encoder samples alike.

        The per-category encoders then take their rows of it instead of running one FPS chain
        per category (same indices: FPS treats each cloud of a batch independently).
        """
        keys = {getattr(encoder, "sampling_key", None) for encoder in self.encoders}
        if len(keys) != 1 or None in keys:
            return None
        encoder: Any = self.encoders[0]
        return encoder.sample(points)

    def forward(self, points: Tensor, category: Tensor) -> tuple[Tensor, Tensor]:
        """Predict shape codes and scales.

        Args:
            points: ``(B, N, 3)`` observed partial clouds, centred, metres, camera orientation.
            category: ``(B,)`` int64 category ids.

        Returns:
            ``codes (B, D)`` and positive ``scale (B, 3)`` along the canonical axes.

        Raises:
            ValueError: Bad shapes or a category outside ``[0, K)``.
        """
        if points.ndim != 3 or points.shape[-1] != 3:
            raise ValueError(f"points must be (B, N, 3), got {tuple(points.shape)}")
        if category.shape != points.shape[:1]:
            raise ValueError(
                f"category must be (B,) = ({points.shape[0]},), got {tuple(category.shape)}"
            )
        if len(category) and not (
            int(category.min()) >= 0 and int(category.max()) < self.num_categories
        ):
            raise ValueError(
                f"category ids must lie in [0, {self.num_categories}), got "
                f"{sorted(set(category.tolist()))}"
            )
        category = category.long()
        feature = self.encode(points, category)
        codes = self.code_head(feature, category)
        scale = scale_from_raw(self.scale_head(feature, category), self.scale_parametrisation)
        return codes, scale
