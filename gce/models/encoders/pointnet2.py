"""PointNet++ multi-scale-grouping encoder as AG-Pose configures it.

See docs/reference-behaviour.md#pointnet2msg-configuration and #point-operations.

Four set-abstraction (SA) levels with two radii each, four feature-propagation (FP) levels and
a 128-d feature per input point; every shared-MLP layer is a 1×1 convolution without bias,
BatchNorm and ReLU, and grouped xyz are relative to the centre (not divided by the radius). The
same class serves the observed partial cloud, the stage-2 shape-code regressor and the
reconstructed global shape (GCE-Pose §3.3-3.4); all sizes live in :class:`PointNet2MSG.Config`.

Two layouts of the shared MLPs compute the same function (equal outputs for equal weights):

- ``channels_last`` (default, for CPU speed): features stay ``(B, S, k, C)`` and layers are
  matmuls on the last dim. The first layer of every SA scale is applied to the N input points
  *before* grouping, ``W [x_j - c; f_j] = (W [x; f])_j - W_xyz c``, and the first FP layer to
  the coarse features before interpolation (both steps are linear), which removes about a
  third of the network's FLOPs (1.00 instead of 1.47 GFLOP per object); in eval mode
  BatchNorm is folded into the matmul. Rounding differs from the conv2d layout at the float32
  level (``W x_j - W c`` loses about one digit to cancellation for points near their centre).
- ``conv2d``: AG-Pose's arrangement, grouping first and 1×1 ``Conv2d`` on ``(B, C, S, k)``.

Parameter and buffer names follow AG-Pose's ``pts_extractor`` (``SA_modules.{i}.mlps.{s}.
layer{j}.conv.weight``, ``...normlayer.bn.*``, ``FP_modules.{i}.mlp...``) and 1×1 conv weights
of shape ``(out, in, 1, 1)`` load as well as ``(out, in)``, so an official checkpoint's
``pts_extractor.*`` entries load directly once the prefix is stripped (with
``exclude_near_origin=True`` and ``fps_tie_rule="kernel"``, the default, to reproduce its FPS).

One distance table per level serves FPS, both ball queries and the 3-NN of the matching FP
level (:func:`gce.geometry.pointops.farthest_point_sample_with_table`).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal, cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gce.config.schema import AT_LEAST_ONE, NON_NEGATIVE, POSITIVE, bounded
from gce.geometry.pointops import (
    FPS_TIE_RULES,
    DistanceTable,
    FpsTieRule,
    ball_query_from_sq_dist,
    farthest_point_sample_with_table,
    group_points,
    three_nn_interpolate,
)
from gce.models.interfaces import PointEncoder

Layout = Literal["channels_last", "conv2d"]


class _PointwiseWeight(nn.Module):
    """A 1×1 convolution's weight, stored ``(out, in)``; ``(out, in, 1, 1)`` checkpoints load."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels))
        nn.init.kaiming_normal_(self.weight)  # pointnet2 pytorch_utils' Conv2d initialisation

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args: Any) -> None:
        key = prefix + "weight"
        value = state_dict.get(key)
        if isinstance(value, Tensor) and value.ndim == 4 and value.shape[2:] == (1, 1):
            state_dict[key] = value.flatten(1)
        super()._load_from_state_dict(state_dict, prefix, *args)


class _Norm(nn.Module):
    """Holds the BatchNorm as ``.bn`` (the key layout of pointnet2's ``_BNBase`` wrapper)."""

    def __init__(self, channels: int, layout: Layout) -> None:
        super().__init__()
        self.bn = (
            nn.BatchNorm1d(channels) if layout == "channels_last" else nn.BatchNorm2d(channels)
        )


class _Layer(nn.Module):
    """One shared-MLP layer: 1×1 conv (no bias) -> BatchNorm -> ReLU."""

    def __init__(self, in_channels: int, out_channels: int, layout: Layout) -> None:
        super().__init__()
        self.conv = _PointwiseWeight(in_channels, out_channels)
        self.normlayer = _Norm(out_channels, layout)

    @property
    def batch_stats(self) -> bool:
        """Whether the BatchNorm normalises with batch statistics (else it is an affine map)."""
        bn = self.normlayer.bn
        return bn.training or not bn.track_running_stats

    def folded(self) -> tuple[Tensor, Tensor]:
        """Weight and bias with the eval-mode BatchNorm folded in."""
        bn = self.normlayer.bn
        running_mean, running_var = cast(Tensor, bn.running_mean), cast(Tensor, bn.running_var)
        scale = bn.weight * torch.rsqrt(running_var + bn.eps)
        return self.conv.weight * scale[:, None], bn.bias - running_mean * scale

    def normalise(self, x: Tensor) -> Tensor:
        """Training-mode BatchNorm of channels-last ``(..., C)`` pre-activations."""
        return self.normlayer.bn(x.reshape(-1, x.shape[-1])).view(x.shape)

    def forward_channels_last(self, x: Tensor, relu: bool = True) -> Tensor:
        """Apply to ``(..., C_in)``."""
        if self.batch_stats:
            y = self.normalise(F.linear(x, self.conv.weight))
        else:
            weight, bias = self.folded()
            y = F.linear(x, weight, bias)
        return F.relu(y, inplace=True) if relu else y

    def forward_conv2d(self, x: Tensor, relu: bool = True) -> Tensor:
        """Apply to ``(B, C_in, H, W)`` as AG-Pose does."""
        y = self.normlayer.bn(F.conv2d(x, self.conv.weight[:, :, None, None]))
        return F.relu(y, inplace=True) if relu else y


class _SharedMLP(nn.Module):
    """Layers ``layer0 .. layer{L-1}`` (AG-Pose's ``SharedMLP`` key names)."""

    def __init__(self, widths: tuple[int, ...], layout: Layout) -> None:
        super().__init__()
        self.depth = len(widths) - 1
        for j in range(self.depth):
            self.add_module(f"layer{j}", _Layer(widths[j], widths[j + 1], layout))

    def layer(self, j: int) -> _Layer:
        """The ``j``-th layer."""
        return getattr(self, f"layer{j}")

    def first_preactivation(self, x: Tensor) -> Tensor:
        """Layer 0's channels-last pre-activation before the norm (eval: folded, with bias)."""
        if self.layer(0).batch_stats:
            return F.linear(x, self.layer(0).conv.weight)
        weight, bias = self.layer(0).folded()
        return F.linear(x, weight, bias)

    def first_weight(self) -> Tensor:
        """Layer 0's weight as the pre-activation uses it (eval: BatchNorm-scaled)."""
        first = self.layer(0)
        return first.conv.weight if first.batch_stats else first.folded()[0]

    def finish_first(self, pre: Tensor) -> Tensor:
        """Norm (training) and ReLU of layer 0's channels-last pre-activation."""
        y = self.layer(0).normalise(pre) if self.layer(0).batch_stats else pre
        return F.relu(y, inplace=True)

    def rest_channels_last(self, x: Tensor, stop: int | None = None) -> Tensor:
        """Layers ``1 .. stop - 1`` (default: all) on channels-last ``x``."""
        for j in range(1, self.depth if stop is None else stop):
            x = self.layer(j).forward_channels_last(x)
        return x

    def forward_conv2d(self, x: Tensor, last_relu: bool = True) -> Tensor:
        """All layers on ``(B, C, H, W)``."""
        for j in range(self.depth):
            x = self.layer(j).forward_conv2d(x, relu=last_relu or j < self.depth - 1)
        return x


class _SetAbstractionMSG(nn.Module):
    """FPS centres, a ball query per radius, shared MLP and max-pool per scale, concatenated."""

    def __init__(
        self,
        npoint: int,
        radii: tuple[float, ...],
        nsamples: tuple[int, ...],
        mlps: tuple[tuple[int, ...], ...],
        in_channels: int,
        use_xyz: bool,
        layout: Layout,
        exclude_near_origin: bool,
        fps_tie_rule: FpsTieRule = "kernel",
    ) -> None:
        super().__init__()
        self.npoint, self.radii, self.nsamples = npoint, radii, nsamples
        self.use_xyz, self.layout, self.exclude_near_origin = use_xyz, layout, exclude_near_origin
        self.fps_tie_rule = fps_tie_rule
        first = in_channels + (3 if use_xyz else 0)
        self.mlps = nn.ModuleList(_SharedMLP((first, *widths), layout) for widths in mlps)
        self.out_channels = sum(widths[-1] for widths in mlps)

    def forward(self, xyz: Tensor, features: Tensor | None) -> tuple[Tensor, Tensor, DistanceTable]:
        """Return centres ``(B, S, 3)``, their features ``(B, S, C_out)`` and the distance table."""
        fps_idx, sq_dist = farthest_point_sample_with_table(
            xyz,
            self.npoint,
            exclude_near_origin=self.exclude_near_origin,
            tie_rule=self.fps_tie_rule,
        )
        new_xyz = group_points(xyz, fps_idx)
        outs = []
        for radius, nsample, mlp in zip(self.radii, self.nsamples, self.mlps, strict=True):
            idx = ball_query_from_sq_dist(radius, nsample, sq_dist)
            if self.layout == "channels_last":
                outs.append(
                    self._scale_channels_last(cast(_SharedMLP, mlp), xyz, new_xyz, features, idx)
                )
            else:
                outs.append(self._scale_conv2d(cast(_SharedMLP, mlp), xyz, new_xyz, features, idx))
        return new_xyz, torch.cat(outs, dim=-1), sq_dist

    def _scale_channels_last(
        self, mlp: _SharedMLP, xyz: Tensor, new_xyz: Tensor, features: Tensor | None, idx: Tensor
    ) -> Tensor:
        parts = ([xyz] if self.use_xyz else []) + ([features] if features is not None else [])
        per_point = mlp.first_preactivation(
            torch.cat(parts, dim=-1) if len(parts) > 1 else parts[0]
        )
        pre = group_points(per_point, idx)  # (B, S, k, C1)
        if self.use_xyz:
            pre.sub_(F.linear(new_xyz, mlp.first_weight()[:, :3]).unsqueeze(2))
        x = mlp.finish_first(pre)
        if mlp.depth == 1:
            return x.amax(dim=2)  # finish_first already applied the ReLU
        x = mlp.rest_channels_last(x, stop=mlp.depth - 1)
        last = mlp.layer(mlp.depth - 1)
        if last.batch_stats:
            return F.relu(last.forward_channels_last(x, relu=False).amax(dim=2))
        # The bias and the ReLU commute with the max-pool: apply them to the pooled features.
        weight, bias = last.folded()
        return F.relu(F.linear(x, weight).amax(dim=2) + bias)

    def _scale_conv2d(
        self, mlp: _SharedMLP, xyz: Tensor, new_xyz: Tensor, features: Tensor | None, idx: Tensor
    ) -> Tensor:
        parts = []
        if self.use_xyz:
            parts.append(group_points(xyz, idx) - new_xyz.unsqueeze(2))
        if features is not None:
            parts.append(group_points(features, idx))
        grouped = torch.cat(parts, dim=-1).permute(0, 3, 1, 2).contiguous()  # (B, C, S, k)
        return mlp.forward_conv2d(grouped).amax(dim=-1).transpose(1, 2)


class _FeaturePropagation(nn.Module):
    """3-NN interpolation of coarse features, concat the skip features, shared MLP."""

    def __init__(self, widths: tuple[int, ...], coarse_channels: int, layout: Layout) -> None:
        super().__init__()
        self.coarse_channels, self.layout = coarse_channels, layout
        self.mlp = _SharedMLP(widths, layout)

    def forward(
        self,
        unknown: Tensor,
        known: Tensor,
        skip: Tensor | None,
        known_features: Tensor,
        sq_dist: DistanceTable,
    ) -> Tensor:
        """Features ``(B, n, C_out)`` at ``unknown`` from ``known`` ones (table ``(B, m, n)``)."""
        if self.layout == "conv2d":
            x = three_nn_interpolate(unknown, known, known_features, sq_dist)
            if skip is not None:
                x = torch.cat([x, skip], dim=-1)
            x = x.transpose(1, 2).unsqueeze(-1).contiguous()  # (B, C, n, 1)
            return self.mlp.forward_conv2d(x).squeeze(-1).transpose(1, 2)
        weight = self.mlp.first_weight()
        coarse = self.coarse_channels
        # Interpolation is linear: project the m coarse features first, interpolate after.
        pre = three_nn_interpolate(
            unknown, known, F.linear(known_features, weight[:, :coarse]), sq_dist
        )
        if skip is not None:
            pre = pre + F.linear(skip, weight[:, coarse:])
        if not self.mlp.layer(0).batch_stats:
            pre = pre + self.mlp.layer(0).folded()[1]
        return self.mlp.rest_channels_last(self.mlp.finish_first(pre))


class PointNet2MSG(PointEncoder):
    """PointNet++ MSG point encoder (AG-Pose's configuration), pure PyTorch, any device."""

    @dataclasses.dataclass
    class Config:
        """Recipe parameters of :class:`PointNet2MSG`; the defaults are AG-Pose's.

        Attributes:
            in_features: Channels of optional per-point input features (0: xyz only).
            npoints: FPS centres per SA level (non-increasing, the last ``>= 3``).
            radii: Ball radii per SA level, one per scale, in the units of the input (m).
            nsamples: Neighbours per SA level and scale.
            sa_mlps: Shared-MLP widths per SA level and scale, after the input width
                (``3 + C_prev`` with ``use_xyz``).
            fp_mlps: Shared-MLP widths per FP level, finest first (FP1 .. FP4); the first
                FP level's last width is ``out_dim``.
            use_xyz: Concatenate relative xyz before the grouped features.
            exclude_near_origin: Reproduce the CUDA FPS kernel's exclusion of points within
                ≈3.16 cm of the origin (a bug for centred clouds, see
                :func:`gce.geometry.pointops.farthest_point_sample`); only for official
                AG-Pose checkpoints.
            fps_tie_rule: How FPS picks among points tied at the largest distance:
                ``kernel`` (default) as the CUDA kernel's thread reduction does, which AG-Pose
                checkpoints need; ``lowest_index`` the lowest index, as pure-PyTorch ports do.
                Ties occur with duplicate points and, with ``exclude_near_origin``, on small
                objects (see :mod:`gce.geometry.pointops`, *FPS tie rule*).
            layout: ``channels_last`` (fast on CPU) or ``conv2d`` (AG-Pose's arrangement);
                equal outputs for equal weights.
        """

        in_features: int = bounded(0, NON_NEGATIVE)
        npoints: tuple[int, ...] = bounded((512, 256, 128, 64), AT_LEAST_ONE)
        radii: tuple[tuple[float, ...], ...] = bounded(
            ((0.01, 0.02), (0.02, 0.04), (0.04, 0.08), (0.08, 0.16)), POSITIVE
        )
        nsamples: tuple[tuple[int, ...], ...] = bounded(
            ((16, 32), (16, 32), (16, 32), (16, 32)), AT_LEAST_ONE
        )
        sa_mlps: tuple[tuple[tuple[int, ...], ...], ...] = bounded(
            (
                ((16, 16, 32), (16, 16, 32)),
                ((32, 32, 64), (32, 32, 64)),
                ((64, 64, 128), (64, 64, 128)),
                ((128, 128, 256), (128, 128, 256)),
            ),
            AT_LEAST_ONE,
        )
        fp_mlps: tuple[tuple[int, ...], ...] = bounded(
            ((128, 128), (256, 256), (256, 256), (512, 512)), AT_LEAST_ONE
        )
        use_xyz: bool = True
        exclude_near_origin: bool = False
        fps_tie_rule: FpsTieRule = "kernel"
        layout: Layout = "channels_last"

        def __post_init__(self) -> None:
            levels = len(self.npoints)
            problems = []
            if levels < 1:
                problems.append("npoints must name at least one SA level")
            for name in ("radii", "nsamples", "sa_mlps", "fp_mlps"):
                if len(getattr(self, name)) != levels:
                    problems.append(
                        f"{name} has {len(getattr(self, name))} levels but npoints has {levels}"
                    )
            if any(b > a for a, b in zip(self.npoints, self.npoints[1:], strict=False)) or (
                levels and self.npoints[-1] < 3
            ):
                problems.append(f"npoints must be non-increasing and >= 3, got {self.npoints}")
            for level, (radii, nsamples, mlps) in enumerate(
                zip(self.radii, self.nsamples, self.sa_mlps, strict=False)
            ):
                if not (len(radii) == len(nsamples) == len(mlps) >= 1):
                    problems.append(
                        f"SA level {level}: radii, nsamples and sa_mlps need one entry per scale, "
                        f"got {len(radii)}, {len(nsamples)}, {len(mlps)}"
                    )
                if any(r <= 0 for r in radii) or any(k < 1 for k in nsamples):
                    problems.append(f"SA level {level}: radii and nsamples must be positive")
                if any(not widths or min(widths) < 1 for widths in mlps):
                    problems.append(f"SA level {level}: every MLP needs positive widths")
            if self.fps_tie_rule not in FPS_TIE_RULES:
                problems.append(
                    f"fps_tie_rule must be one of {', '.join(FPS_TIE_RULES)}, "
                    f"got {self.fps_tie_rule!r}"
                )
            if any(not widths or min(widths) < 1 for widths in self.fp_mlps):
                problems.append("fp_mlps: every MLP needs positive widths")
            if self.in_features < 0 or (not self.use_xyz and self.in_features == 0):
                problems.append("in_features must be >= 0, and > 0 when use_xyz is false")
            if problems:
                raise ValueError("invalid PointNet2MSG config: " + "; ".join(problems))

        @classmethod
        def tiny(cls, **overrides: Any) -> PointNet2MSG.Config:
            """A two-level network of a few thousand parameters, for tests and demos."""
            fields: dict[str, Any] = {
                "npoints": (32, 8),
                "radii": ((0.05, 0.1), (0.1, 0.2)),
                "nsamples": ((4, 8), (4, 8)),
                "sa_mlps": (((8, 16), (8, 16)), ((16, 16), (16, 16))),
                "fp_mlps": ((16, 16), (32,)),
            }
            return cls(**{**fields, **overrides})

    def __init__(self, config: PointNet2MSG.Config) -> None:
        super().__init__(config)
        self.in_features = config.in_features
        self.out_dim = config.fp_mlps[0][-1]
        self.SA_modules = nn.ModuleList()
        channels = [config.in_features]
        for npoint, radii, nsamples, mlps in zip(
            config.npoints, config.radii, config.nsamples, config.sa_mlps, strict=True
        ):
            sa = _SetAbstractionMSG(
                npoint,
                radii,
                nsamples,
                mlps,
                channels[-1],
                config.use_xyz,
                config.layout,
                config.exclude_near_origin,
                config.fps_tie_rule,
            )
            self.SA_modules.append(sa)
            channels.append(sa.out_channels)
        self.FP_modules = nn.ModuleList()
        for level, widths in enumerate(config.fp_mlps):
            coarse = (
                config.fp_mlps[level + 1][-1] if level + 1 < len(config.fp_mlps) else channels[-1]
            )
            first = coarse + channels[level]
            self.FP_modules.append(_FeaturePropagation((first, *widths), coarse, config.layout))

    def forward(self, xyz: Tensor, features: Tensor | None = None) -> Tensor:
        """Per-point features.

        Args:
            xyz: ``(B, N, 3)`` points (AG-Pose: centred, metres), ``N >= npoints[0]``.
            features: ``(B, N, in_features)`` or ``None`` when ``in_features == 0``.

        Returns:
            ``(B, N, out_dim)``.
        """
        self._check_inputs(xyz, features)
        level_xyz, level_features, tables = [xyz], [features], []
        for sa in self.SA_modules:
            new_xyz, new_features, sq_dist = sa(level_xyz[-1], level_features[-1])
            level_xyz.append(new_xyz)
            level_features.append(new_features)
            tables.append(sq_dist)
        coarse = level_features[-1]
        for level in reversed(range(len(self.FP_modules))):
            coarse = self.FP_modules[level](
                level_xyz[level],
                level_xyz[level + 1],
                level_features[level],
                coarse,
                tables[level],
            )
        return cast(Tensor, coarse)  # the coarsest level always has features

    def _check_inputs(self, xyz: Tensor, features: Tensor | None) -> None:
        if xyz.ndim != 3 or xyz.shape[-1] != 3:
            raise ValueError(f"xyz must be (B, N, 3), got {tuple(xyz.shape)}")
        if xyz.shape[1] < self.config.npoints[0]:
            raise ValueError(
                f"PointNet2MSG samples {self.config.npoints[0]} centres at its first level, but "
                f"the cloud has only {xyz.shape[1]} points; give more points or lower npoints"
            )
        if self.in_features == 0 and features is not None:
            raise ValueError("this PointNet2MSG has in_features=0 but was given features")
        if self.in_features and (
            features is None or tuple(features.shape) != (*xyz.shape[:2], self.in_features)
        ):
            got = None if features is None else tuple(features.shape)
            raise ValueError(
                f"features must be (B, N, {self.in_features}) = "
                f"{(*xyz.shape[:2], self.in_features)}, got {got}"
            )

    def example_inputs(self, batch_size: int = 2) -> tuple[Any, ...]:
        """Noisy spheres of radius 0.1 with ``2 * npoints[0]`` points (and random features)."""
        points = 2 * self.config.npoints[0]
        direction = F.normalize(torch.randn(batch_size, points, 3), dim=-1)
        xyz = direction * 0.1 + 0.005 * torch.randn(batch_size, points, 3)
        features = torch.randn(batch_size, points, self.in_features) if self.in_features else None
        return (xyz, features)
