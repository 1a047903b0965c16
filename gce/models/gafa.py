"""Geometric-Aware Feature Aggregator, GAFA (paper §3.1; docs/reference-behaviour.md#gafa).

Each block enriches keypoint features with (1) their k nearest observed points — neighbour
features plus a relative positional encoding, weighted by ``softmax(cosine / τ)`` over the k
neighbours with τ = 5 (a divisor, so the weights are nearly uniform) — and (2) the other
keypoints: an absolute PE of each keypoint, the mean over all keypoints j of a PE of
``kpt_i - kpt_j``, and the mean keypoint feature, fused by an MLP; then an output MLP. Every
stage is residual with a ReLU. Two blocks, k = 16 then 32, width 256. The per-point features are
the same raw features for both blocks.

Gradient stop (docs/reference-behaviour.md#gradient-stops): the keypoint positions enter GAFA
detached (AG-Pose passes
``kpt_3d.detach()``); :attr:`GeometricAwareFeatureAggregator.Config.detach_keypoints` keeps it.

Exact reformulations (same function, different evaluation order; outputs agree to float
rounding, tested against the literal evaluation):

- ``mean_j fc_delta_l(kpt_i - kpt_j)``: the last layer is affine, so the mean is taken over the
  second layer's ReLU output and the last layer runs once per keypoint instead of once per pair
  (96x fewer FLOPs in that layer); the first layer is affine too, so
  ``W(kpt_i - kpt_j) + b = (W kpt_i + b) - W kpt_j`` is formed from per-keypoint products.
- ``fc_delta_1(concat(knn_feature, fc_delta(rel)))``: its first Linear is split into the
  feature and PE halves; the feature half is applied to the N point features once and gathered,
  instead of to the M·k gathered copies (gather and a per-point linear map commute), and the PE
  half is composed with ``fc_delta``'s last Linear (two affine maps in a row), so one 256x256
  product per neighbour is saved.

- The cosine similarity of the query to its k neighbours is ``q·n / (|q| |n|)`` from a batched
  matrix-vector product and the norms (no normalised ``(B, M, k, d)`` copies), the pair
  encoding runs over chunks of keypoints so its ``(B, M, M, d)`` tensor is never whole, and the
  ReLUs after affine layers run in place. Inference at the paper configuration, batch 8,
  without the image encoder: docs/performance.md#gafa-memory-traffic.

At the paper configuration this is 2.56 instead of 5.83 GFLOPs per object for the two blocks
(FlopCounterMode, batch 1).

The kNN uses :func:`gce.geometry.pointops.knn` (ascending Euclidean distance, ties to the lower
index, no gradient), as AG-Pose's ``argsort`` of the distance matrix.
"""

from __future__ import annotations

import dataclasses
from typing import cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gce.geometry.pointops import group_points, knn
from gce.models.checkpointing import maybe_checkpoint
from gce.models.chunking import over_row_chunks

__all__ = ["GAFABlock", "GeometricAwareFeatureAggregator"]


def _pe_mlp(d_model: int) -> nn.Sequential:
    # In-place ReLUs: each follows a Linear, whose backward does not read its output.
    return nn.Sequential(
        nn.Linear(3, 64),
        nn.ReLU(inplace=True),
        nn.Linear(64, d_model),
        nn.ReLU(inplace=True),
        nn.Linear(d_model, d_model),
    )


def _channels_last(layers: nn.Sequential, x: Tensor) -> Tensor:
    """AG-Pose's ``Conv1d(k=1)`` / ``BatchNorm1d`` / ``ReLU`` stack applied to ``(B, M, C)``.

    The same function as ``layers(x.transpose(1, 2)).transpose(1, 2)`` (the parameters keep
    AG-Pose's names and shapes), evaluated as matmuls on the last dimension: on a CPU a 1x1
    ``Conv1d`` runs through the im2col convolution and the two transposes copy the tensor.
    """
    for layer in layers:
        if isinstance(layer, nn.Conv1d):
            x = F.linear(x, layer.weight[:, :, 0], layer.bias)
        elif isinstance(layer, nn.modules.batchnorm._BatchNorm):  # also its DDP sync forms
            x = layer(x.reshape(-1, x.shape[-1])).view(x.shape)
        else:
            x = layer(x)
    return x


def _cosine_to_neighbours(query: Tensor, neighbours: Tensor, eps: float = 1e-8) -> Tensor:
    """``F.cosine_similarity(query.unsqueeze(2), neighbours, dim=-1)`` without its temporaries.

    The same quantity, ``q·n / (max(|q|, eps) max(|n|, eps))``, formed from a batched
    matrix-vector product and the norms instead of two normalised ``(B, M, k, d)`` copies
    and their product.

    Args:
        query: ``(B, M, d)``.
        neighbours: ``(B, M, k, d)``.
        eps: Lower bound of each norm (``F.cosine_similarity``'s).

    Returns:
        ``(B, M, k)``.
    """
    dot = torch.matmul(neighbours, query.unsqueeze(-1)).squeeze(-1)
    norms = torch.linalg.vector_norm(neighbours, dim=-1).clamp_min(eps)
    return dot / (norms * torch.linalg.vector_norm(query, dim=-1, keepdim=True).clamp_min(eps))


class GAFABlock(nn.Module):
    """One GAFA block (AG-Pose ``GAFA_block``).

    Args:
        k: Nearest observed points per keypoint.
        d_model: Feature width.
        tau: Divisor of the cosine similarity before the softmax over neighbours (5.0).
    """

    def __init__(self, k: int, d_model: int = 256, tau: float = 5.0) -> None:
        super().__init__()
        self.k = k
        self.tau = tau
        self.fc_in = nn.Sequential(
            nn.Conv1d(d_model, d_model, 1),
            nn.BatchNorm1d(d_model),
            nn.ReLU(),
            nn.Conv1d(d_model, d_model, 1),
        )
        self.fc_delta = _pe_mlp(d_model)
        self.fc_delta_1 = nn.Sequential(
            nn.Linear(2 * d_model, d_model), nn.ReLU(), nn.Linear(d_model, d_model)
        )
        self.fc_delta_l = _pe_mlp(d_model)
        self.fc_delta_abs = _pe_mlp(d_model)
        self.fuse_mlp = nn.Sequential(
            nn.Conv1d(3 * d_model, d_model, 1),
            nn.BatchNorm1d(d_model),
            nn.ReLU(),
            nn.Conv1d(d_model, d_model, 1),
            nn.BatchNorm1d(d_model),
            nn.ReLU(),
        )
        self.out_mlp = nn.Sequential(
            nn.Linear(d_model, d_model), nn.ReLU(), nn.Linear(d_model, d_model)
        )

    def _neighbour_embedding(
        self, kpt_xyz: Tensor, projected_features: Tensor, points: Tensor, idx: Tensor
    ) -> Tensor:
        """``fc_delta_1(concat(knn_feature, fc_delta(kpt - knn_xyz)))``: (B, m, k, d).

        ``projected_features`` are the point features already multiplied by the feature half
        of ``fc_delta_1``'s first weight (:meth:`_project_point_features`).
        """
        knn_xyz = group_points(points, idx)  # (B, m, k, 3)
        pos_hidden = self.fc_delta[:4](kpt_xyz.unsqueeze(2) - knn_xyz)  # (B, m, k, d)
        first, pos_last = cast(nn.Linear, self.fc_delta_1[0]), cast(nn.Linear, self.fc_delta[4])
        w_pos = first.weight[:, first.in_features - pos_last.out_features :]
        # Two affine maps in a row, composed once: W_pos (W4 h + b4) = (W_pos W4) h + W_pos b4.
        weight = w_pos @ pos_last.weight
        bias = first.bias + w_pos @ pos_last.bias
        gathered = group_points(projected_features, idx)
        shape = gathered.shape
        hidden = torch.addmm(
            gathered.view(-1, shape[-1]), pos_hidden.reshape(-1, pos_hidden.shape[-1]), weight.t()
        )
        # In place: addmm's backward does not read its output, nor ReLU's its input.
        hidden = hidden.add_(bias).relu_().view(shape)
        return self.fc_delta_1[2](hidden)

    def _project_point_features(self, point_features: Tensor) -> Tensor:
        """The feature half of ``fc_delta_1``'s first Linear, applied once per point."""
        first = cast(nn.Linear, self.fc_delta_1[0])
        return F.linear(point_features, first.weight[:, : point_features.shape[-1]])

    def _local_context(
        self,
        query: Tensor,
        kpt_xyz: Tensor,
        point_features: Tensor,
        points: Tensor,
        idx: Tensor,
    ) -> Tensor:
        """Softmax(cosine / τ)-weighted sum of the neighbour embeddings: (B, M, d).

        Keypoints run in chunks (every step is per keypoint), so the (B, m, k, d) neighbour
        tensors of one chunk stay in cache instead of being allocated whole.
        """
        projected = self._project_point_features(point_features)

        def rows(part: slice) -> Tensor:
            neighbours = self._neighbour_embedding(
                kpt_xyz[:, part], projected, points, idx[:, part]
            )
            weights = _cosine_to_neighbours(query[:, part], neighbours)
            weights = F.softmax(weights / self.tau, dim=2)  # (B, m, k)
            return torch.matmul(weights.unsqueeze(2), neighbours).squeeze(2)

        batch, count = kpt_xyz.shape[:2]
        return over_row_chunks(rows, count, batch * self.k * projected.shape[-1])

    def _pair_encoding(self, kpt_xyz: Tensor) -> Tensor:
        """``mean_j fc_delta_l(kpt_i - kpt_j)``: (B, M, d), evaluated exactly but cheaply."""
        lin0 = cast(nn.Linear, self.fc_delta_l[0])
        lin2, lin4 = cast(nn.Linear, self.fc_delta_l[2]), self.fc_delta_l[4]
        proj = F.linear(kpt_xyz, lin0.weight)  # (B, M, 64)
        shifted = proj + lin0.bias

        def rows(part: slice) -> Tensor:
            pre = shifted[:, part].unsqueeze(2) - proj.unsqueeze(1)  # (B, m, M, 64)
            return lin2(pre.relu_()).relu_().mean(dim=2)

        # Keypoints i in chunks (each row's mean over j is unchanged): the whole (B, M, M, d)
        # pair tensor is 75 MB at the paper's batch 8.
        batch, count = proj.shape[:2]
        return lin4(over_row_chunks(rows, count, batch * count * lin2.out_features))

    def forward(
        self,
        kpt_features: Tensor,
        kpt_xyz: Tensor,
        point_features: Tensor,
        points: Tensor,
        neighbour_idx: Tensor | None = None,
    ) -> Tensor:
        """Aggregate local and keypoint-global context.

        Args:
            kpt_features: ``(B, M, d)``.
            kpt_xyz: ``(B, M, 3)`` keypoint positions (already detached by the aggregator).
            point_features: ``(B, N, d)`` per-point features.
            points: ``(B, N, 3)`` observed points, same frame as ``kpt_xyz``.
            neighbour_idx: ``(B, M, >= k)`` the keypoints' nearest points in ascending order
                (:func:`gce.geometry.pointops.knn`); computed here when ``None``.

        Returns:
            ``(B, M, d)`` updated keypoint features.
        """
        if neighbour_idx is None:
            neighbour_idx = knn(kpt_xyz, points, self.k)[1]
        pre = kpt_features
        query = _channels_last(self.fc_in, kpt_features)  # (B, M, d)
        local = self._local_context(
            query, kpt_xyz, point_features, points, neighbour_idx[..., : self.k]
        )
        kpt_features = F.relu(local + pre)

        pre = kpt_features
        pos = self.fc_delta_abs(kpt_xyz) + self._pair_encoding(kpt_xyz)
        glob = kpt_features.mean(dim=1, keepdim=True).expand_as(kpt_features)
        fused = _channels_last(self.fuse_mlp, torch.cat((kpt_features, glob, pos), dim=2))
        kpt_features = F.relu(fused + pre)
        return F.relu(kpt_features + self.out_mlp(kpt_features))


class GeometricAwareFeatureAggregator(nn.Module):
    """GAFA: keypoint features enriched by kNN geometry and the other keypoints.

    Args:
        config: Width, neighbour counts per block and the neighbour-weight divisor.
    """

    @dataclasses.dataclass
    class Config:
        """GAFA hyper-parameters (defaults: AG-Pose).

        Attributes:
            dim: Feature width d (256).
            neighbours: k of each block; its length is the number of blocks ((16, 32)).
            tau: Divisor of the cosine similarity over the neighbours (5.0).
            detach_keypoints: Stop the gradient into the keypoint positions (AG-Pose: yes).
        """

        dim: int = 256
        neighbours: tuple[int, ...] = (16, 32)
        tau: float = 5.0
        detach_keypoints: bool = True

    def __init__(self, config: Config | None = None) -> None:
        super().__init__()
        self.config = config = config or self.Config()
        self.GAFA_blocks = nn.ModuleList(
            GAFABlock(k, config.dim, config.tau) for k in config.neighbours
        )
        self.activation_checkpointing = False

    def forward(
        self, kpt_features: Tensor, kpt_xyz: Tensor, point_features: Tensor, points: Tensor
    ) -> Tensor:
        """Run the blocks in order.

        Args:
            kpt_features: ``(B, M, d)`` keypoint features (from the detector).
            kpt_xyz: ``(B, M, 3)`` keypoints (detached here when ``detach_keypoints``).
            point_features: ``(B, N, d)`` the per-point features the detector saw.
            points: ``(B, N, 3)`` observed points, same frame as the keypoints.

        Returns:
            ``(B, M, d)`` aggregated keypoint features.
        """
        if points.shape[1] < max(self.config.neighbours):
            raise ValueError(
                f"GAFA needs at least {max(self.config.neighbours)} points for its kNN, got "
                f"{points.shape[1]}"
            )
        if self.config.detach_keypoints:
            kpt_xyz = kpt_xyz.detach()
        # One kNN at the largest k serves every block: its first k columns are the k nearest
        # (ascending, ties to the lower index), and it stays outside the checkpointed blocks.
        neighbour_idx = knn(kpt_xyz, points, max(self.config.neighbours))[1]
        for block in self.GAFA_blocks:
            kpt_features = maybe_checkpoint(
                self.activation_checkpointing,
                block,
                block,
                kpt_features,
                kpt_xyz,
                point_features,
                points,
                neighbour_idx,
            )
        return kpt_features

    def set_activation_checkpointing(self, enabled: bool) -> None:
        """Recompute each block's activations in backward (the kNN is not redone)."""
        self.activation_checkpointing = enabled
