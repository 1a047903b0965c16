"""PointNet++ multi-scale-grouping encoder as AG-Pose configures it.

See docs/reference-behaviour.md#pointnet2msg-configuration and #point-operations.

Four set-abstraction (SA) levels with two radii each, four feature-propagation (FP) levels and
a 128-d feature per input point; every shared-MLP layer is a 1×1 convolution without bias,
BatchNorm and ReLU, and grouped xyz are relative to the centre (not divided by the radius). The
same class serves the observed partial cloud, the stage-2 shape-code regressor and the
reconstructed global shape (GCE-Pose §3.3-3.4); all sizes live in
:class:`gce.config.components.encoders.PointNet2MSGConfig`.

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

from typing import Any, cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gce.config.components.encoders import Layout, PointNet2MSGConfig
from gce.geometry.pointops import (
    DistanceTable,
    FpsTieRule,
    ball_query_from_sq_dist,
    farthest_point_sample_with_table,
    group_points,
    interpolate_three,
    three_nn_weights,
)
from gce.models.checkpointing import maybe_checkpoint
from gce.models.chunking import over_row_chunks
from gce.models.encoders.sampling import LevelSamples, SamplingPlan, shared_plan
from gce.models.interfaces import PointEncoder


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
        samples = self.sample(xyz)
        new_features = self.features(xyz, samples.new_xyz, features, *samples.neighbours)
        return samples.new_xyz, new_features, samples.sq_dist

    def sample(self, xyz: Tensor) -> LevelSamples:
        """FPS centres of ``xyz`` with their distance table and one ball query per radius."""
        fps_idx, sq_dist = farthest_point_sample_with_table(
            xyz,
            self.npoint,
            exclude_near_origin=self.exclude_near_origin,
            tie_rule=self.fps_tie_rule,
        )
        neighbours = tuple(
            ball_query_from_sq_dist(radius, nsample, sq_dist)
            for radius, nsample in zip(self.radii, self.nsamples, strict=True)
        )
        new_xyz = group_points(xyz, fps_idx)
        interpolation = three_nn_weights(xyz, new_xyz, sq_dist)
        return LevelSamples(new_xyz, sq_dist, neighbours, interpolation)

    def features(
        self, xyz: Tensor, new_xyz: Tensor, features: Tensor | None, *neighbours: Tensor
    ) -> Tensor:
        """The level's features ``(B, S, C_out)`` at the sampled centres (no sampling here)."""
        outs = []
        for mlp, idx in zip(self.mlps, neighbours, strict=True):
            if self.layout == "channels_last":
                outs.append(
                    self._scale_channels_last(cast(_SharedMLP, mlp), xyz, new_xyz, features, idx)
                )
            else:
                outs.append(self._scale_conv2d(cast(_SharedMLP, mlp), xyz, new_xyz, features, idx))
        return torch.cat(outs, dim=-1)

    def _scale_channels_last(
        self, mlp: _SharedMLP, xyz: Tensor, new_xyz: Tensor, features: Tensor | None, idx: Tensor
    ) -> Tensor:
        parts = ([xyz] if self.use_xyz else []) + ([features] if features is not None else [])
        per_point = mlp.first_preactivation(
            torch.cat(parts, dim=-1) if len(parts) > 1 else parts[0]
        )
        batch, centres, nsample = idx.shape
        if any(mlp.layer(j).batch_stats for j in range(mlp.depth)):
            return self._grouped_mlp(mlp, per_point, new_xyz, idx)
        # Without batch statistics every centre is independent: centres in chunks keep the
        # (B, s, k, C) grouped tensors in cache instead of allocating them whole.
        widest = max(mlp.layer(j).conv.weight.shape[0] for j in range(mlp.depth))
        return over_row_chunks(
            lambda part: self._grouped_mlp(mlp, per_point, new_xyz[:, part], idx[:, part]),
            centres,
            batch * nsample * widest,
        )

    def _grouped_mlp(
        self, mlp: _SharedMLP, per_point: Tensor, new_xyz: Tensor, idx: Tensor
    ) -> Tensor:
        """Group layer 0's per-point pre-activations, finish the MLP, max-pool: (B, S, C)."""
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
        self, skip: Tensor | None, known_features: Tensor, weight: Tensor, idx: Tensor
    ) -> Tensor:
        """Features ``(B, n, C_out)`` at the level's points from its centres' ``(B, m, C)``.

        ``weight`` and ``idx`` (``(B, n, 3)``) are the level's 3-NN interpolation
        (:attr:`gce.models.encoders.sampling.LevelSamples.interpolation`).
        """
        if self.layout == "conv2d":
            x = interpolate_three(known_features, weight, idx)
            if skip is not None:
                x = torch.cat([x, skip], dim=-1)
            x = x.transpose(1, 2).unsqueeze(-1).contiguous()  # (B, C, n, 1)
            return self.mlp.forward_conv2d(x).squeeze(-1).transpose(1, 2)
        coarse = self.coarse_channels
        # Interpolation is linear: project the m coarse features first, interpolate after.
        first = self.mlp.first_weight()
        pre = interpolate_three(F.linear(known_features, first[:, :coarse]), weight, idx)
        if skip is not None:
            pre = pre + F.linear(skip, first[:, coarse:])
        if not self.mlp.layer(0).batch_stats:
            pre = pre + self.mlp.layer(0).folded()[1]
        return self.mlp.rest_channels_last(self.mlp.finish_first(pre))


class PointNet2MSG(PointEncoder):
    """PointNet++ MSG point encoder (AG-Pose's configuration), pure PyTorch, any device."""

    Config = PointNet2MSGConfig

    def __init__(self, config: PointNet2MSGConfig) -> None:
        super().__init__(config)
        self.in_features = config.in_features
        self.out_dim = config.fp_mlps[0][-1]
        self.min_points = config.npoints[0]
        self.activation_checkpointing = False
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

    def forward(
        self, xyz: Tensor, features: Tensor | None = None, plan: SamplingPlan | None = None
    ) -> Tensor:
        """Per-point features.

        Args:
            xyz: ``(B, N, 3)`` points (AG-Pose: centred, metres), ``N >= npoints[0]``.
            features: ``(B, N, in_features)`` or ``None`` when ``in_features == 0``.
            plan: The cloud's sampling from :meth:`sample` (made here when ``None``).

        Returns:
            ``(B, N, out_dim)``.
        """
        self._check_inputs(xyz, features)
        if plan is None:
            plan = self.sample(xyz)
        elif plan.key != self.sampling_key or plan.levels[0].sq_dist.values.shape[::2] != (
            xyz.shape[0],
            xyz.shape[1],
        ):
            raise ValueError(
                f"the sampling plan was made for {plan.key} on clouds "
                f"{tuple(plan.levels[0].sq_dist.values.shape[::2])}, not for this encoder's "
                f"{self.sampling_key} on {tuple(xyz.shape[:2])}"
            )
        level_xyz, level_features = [xyz], [features]
        for module, samples in zip(self.SA_modules, plan.levels, strict=True):
            sa = cast(_SetAbstractionMSG, module)
            level_features.append(
                maybe_checkpoint(
                    self.activation_checkpointing,
                    sa,
                    sa.features,
                    level_xyz[-1],
                    samples.new_xyz,
                    level_features[-1],
                    *samples.neighbours,
                )
            )
            level_xyz.append(samples.new_xyz)
        coarse = level_features[-1]
        for level in reversed(range(len(self.FP_modules))):
            coarse = maybe_checkpoint(
                self.activation_checkpointing,
                self.FP_modules[level],
                self.FP_modules[level],
                level_features[level],
                coarse,
                *plan.levels[level].interpolation,
            )
        return cast(Tensor, coarse)  # the coarsest level always has features

    @property
    def sampling_key(self) -> tuple[Any, ...]:
        """What determines the sampling: two encoders with equal keys sample a cloud alike."""
        c = self.config
        return (
            "pointnet2_msg",
            c.npoints,
            c.radii,
            c.nsamples,
            c.exclude_near_origin,
            c.fps_tie_rule,
        )

    def sample(self, xyz: Tensor) -> SamplingPlan:
        """FPS centres, distance tables and ball queries of every SA level of ``xyz``.

        Inside :func:`shared_point_sampling` a plan is made once per cloud and reused by every
        encoder with the same :attr:`sampling_key` (the pose network's point encoder and the
        stage-2 regressor read the same centred cloud in evaluation).
        """
        return shared_plan(self.sampling_key, xyz, self._sample)

    def _sample(self, xyz: Tensor) -> SamplingPlan:
        levels, level_xyz = [], xyz
        for module in self.SA_modules:
            levels.append(cast(_SetAbstractionMSG, module).sample(level_xyz))
            level_xyz = levels[-1].new_xyz
        return SamplingPlan(self.sampling_key, tuple(levels))

    def set_activation_checkpointing(self, enabled: bool) -> None:
        """Recompute the SA and FP levels' activations in backward (sampling is not redone)."""
        self.activation_checkpointing = enabled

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
