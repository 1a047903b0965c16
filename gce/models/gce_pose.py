"""The GCE-Pose network (paper §3, Fig. 2): AG-Pose's keypoint core with the GCE fusion.

Forward pass, per object (AG-Pose ``model/Net.py``; docs/reference-behaviour.md#gce-fusion-slot):

1. Centre the (augmented) observed points on ``center``
   (docs/reference-behaviour.md#centring-and-outputs).
2. Robust partial features (§3.1): PointNet++ geometry (C1 = 128) ⊕ image tokens at the
   points projected to C2 = 128 (:class:`~gce.models.image_features.PointImageFeatures`,
   computed at the chosen pixels only) → F_partial (B, N, C = 256), geometry first.
3. IAKD keypoints (M = 96) and GAFA aggregation (§3.1).
4. The keypoint reconstructor reads the GAFA features (before the fusion), as in AG-Pose.
5. The prior (§3.2) gives the global points and semantics from the **un-augmented** centred
   cloud; the fusion (§3.3, eqs. 10-14) enhances the keypoint features with them.
6. NOCS predictor and pose/size head (§3.4) read the enhanced features.

All outputs are in the network's input frame (the augmented camera frame during training);
the pose task maps them back with the batch's augmentation transform.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NamedTuple

import torch
from torch import Tensor, nn

from gce.config.network import NetworkConfig
from gce.models.encoders.sampling import shared_point_sampling
from gce.models.gafa import GeometricAwareFeatureAggregator
from gce.models.heads import NOCSPredictor, PoseSizeEstimator, Reconstructor
from gce.models.image_features import PointImageFeatures
from gce.models.interfaces import Fusion, ImageEncoder, PointEncoder, Prior, run_component
from gce.models.keypoints import KeypointDetector


class NetworkOutput(NamedTuple):
    """Outputs in the network's input frame (metres), see the module docstring."""

    keypoints: Tensor
    keypoint_nocs: Tensor
    reconstruction: Tensor
    reconstruction_delta: Tensor
    rotation: Tensor
    translation: Tensor
    size: Tensor
    heatmap: Tensor


class GCEPoseNet(nn.Module):
    """GCE-Pose: AG-Pose keypoints + global-context fusion + NOCS and pose/size heads.

    Args:
        config: Widths and counts of the core.
        num_categories: Classes of the dataset (per-category NOCS heads).
        image_encoder: Image encoder (frozen DINOv2, or a demo encoder).
        point_encoder: Per-point geometry encoder with ``out_dim == C1``.
        prior: Global-context prior (Table 2 row); ``none`` for the AG-Pose baseline.
        fusion: Fusion of keypoint features with the prior (``none`` passes through).
        observation_tokens: Image-encoder token type of the observation (paper: ``value``;
            AG-Pose: ``prenorm``).
    """

    def __init__(
        self,
        config: NetworkConfig,
        num_categories: int,
        image_encoder: ImageEncoder,
        point_encoder: PointEncoder,
        prior: Prior,
        fusion: Fusion,
        observation_tokens: str | None = None,
    ) -> None:
        super().__init__()
        c = config
        if point_encoder.out_dim != c.point_feature_dim:
            raise ValueError(
                f"the point encoder outputs {point_encoder.out_dim} channels but the network "
                f"needs feature_dim - image_feature_dim = {c.point_feature_dim}"
            )
        if fusion.feature_dim != c.feature_dim:
            raise ValueError(
                f"the fusion works on {fusion.feature_dim}-d features, the network on "
                f"{c.feature_dim}-d ones; set the fusion's feature_dim to {c.feature_dim}"
            )
        if observation_tokens is not None and observation_tokens not in image_encoder.token_types:
            raise ValueError(
                f"the image encoder offers token types {image_encoder.token_types}, not "
                f"{observation_tokens!r}"
            )
        self.config = c
        self.observation_tokens = observation_tokens
        self.image_encoder = image_encoder
        self.point_encoder = point_encoder
        self.feature_mlp = PointImageFeatures(
            image_encoder.out_dim, c.image_feature_dim, order=c.image_projection_order
        )
        self.IAKD = KeypointDetector(
            KeypointDetector.Config(
                num_keypoints=c.num_keypoints,
                dim=c.feature_dim,
                num_blocks=c.detector_blocks,
                num_heads=c.attention_heads,
                dim_ffn=c.attention_ffn,
                temperature=c.detector_temperature,
            )
        )
        self.GAFA = GeometricAwareFeatureAggregator(
            GeometricAwareFeatureAggregator.Config(
                dim=c.feature_dim, neighbours=tuple(c.gafa_neighbours), tau=c.gafa_tau
            )
        )
        self.reconstructor = Reconstructor(
            Reconstructor.Config(
                dim=c.feature_dim,
                hidden=c.reconstructor_hidden,
                points_per_keypoint=c.points_per_keypoint,
            )
        )
        self.prior = prior
        self.fusion = fusion
        self.nocs_predictor = NOCSPredictor(
            NOCSPredictor.Config(
                dim=c.feature_dim,
                hidden=c.nocs_hidden,
                num_blocks=c.nocs_blocks,
                num_heads=c.attention_heads,
                dim_ffn=c.attention_ffn,
                num_categories=num_categories,
                bins=c.nocs_bins,
            )
        )
        self.estimator = PoseSizeEstimator(
            PoseSizeEstimator.Config(
                dim=c.feature_dim,
                hidden=c.pose_hidden,
                bottleneck=c.pose_bottleneck,
                norm=c.pose_head_norm,
                rotation=c.pose_rotation,
            )
        )
        self.set_activation_checkpointing(c.activation_checkpointing)

    DENSE_BLOCKS = ("IAKD", "GAFA_blocks", "reconstructor", "nocs_predictor", "estimator")
    """Submodules of matmuls and elementwise work only: what :meth:`compile_dense` compiles."""

    def compile_dense(self, **options: Any) -> None:
        """``torch.compile`` the dense blocks in place (parameter names unchanged).

        The encoders' point sampling (sequential FPS steps, data-dependent ball queries) is
        left eager: tracing it would unroll hundreds of steps for no gain.

        Args:
            **options: Passed to ``torch.compile`` (e.g. ``mode="max-autotune"``).
        """
        for name in self.DENSE_BLOCKS:
            module = getattr(self, name, None) or getattr(self.GAFA, name, None)
            modules = module if isinstance(module, nn.ModuleList) else [module]
            for block in modules:
                if block is not None:
                    block.compile(**options)

    def set_activation_checkpointing(self, enabled: bool) -> None:
        """Switch checkpointing on every submodule that offers it (PointNet++ encoders, GAFA).

        The frozen image encoder and the prior run without autograd, so it changes nothing
        there.
        """
        for module in self.modules():
            switch = getattr(module, "set_activation_checkpointing", None)
            if module is not self and callable(switch):
                switch(enabled)

    def image_tokens(self, image: Tensor) -> Tensor:
        """Run the image encoder (without autograd when it has no trainable weights)."""
        trainable = any(p.requires_grad for p in self.image_encoder.parameters())
        with torch.set_grad_enabled(trainable and torch.is_grad_enabled()):
            return self.image_encoder(image, token_type=self.observation_tokens)

    def forward_batch(self, batch: Mapping[str, Any]) -> NetworkOutput:
        """Run :meth:`forward` on a batch in the data format of :mod:`gce.data.sample`.

        Reads ``points``, ``center``, the image encoder's input (``batch[input_key]``),
        ``choose``, ``category`` and, when present, the un-augmented ``points_camera``.
        """
        return self(
            points=batch["points"],
            center=batch["center"],
            image=batch[self.image_encoder.input_key],
            choose=batch["choose"],
            category=batch["category"],
            observed=batch.get("points_camera"),
        )

    def forward(
        self,
        points: Tensor,
        center: Tensor,
        image: Tensor,
        choose: Tensor,
        category: Tensor,
        observed: Tensor | None = None,
    ) -> NetworkOutput:
        """Predict keypoints, NOCS, reconstruction and pose for a batch of objects.

        Args:
            points: ``(B, N, 3)`` observed points in the input frame (augmented in training).
            center: ``(B, 3)`` the centroid to subtract.
            image: ``(B, C_in, S, S)`` the image encoder's input crop.
            choose: ``(B, N)`` int64 pixel index of each point in the ``S x S`` crop.
            category: ``(B,)`` int64 class ids.
            observed: ``(B, N, 3)`` un-augmented points for the prior (default ``points``).

        Returns:
            Outputs in the input frame; translation is the object centre (``center`` added).
        """
        with shared_point_sampling():
            return self._forward(points, center, image, choose, category, observed)

    def _forward(
        self,
        points: Tensor,
        center: Tensor,
        image: Tensor,
        choose: Tensor,
        category: Tensor,
        observed: Tensor | None,
    ) -> NetworkOutput:
        offset = center[:, None, :]
        centred = points - offset
        tokens = self.image_tokens(image)
        image_features = self.feature_mlp(tokens, choose, (image.shape[-2], image.shape[-1]))
        batch, num_points, _ = centred.shape
        c = self.config
        point_features = run_component(
            self.point_encoder,
            "point encoder",
            {"output": (batch, num_points, c.point_feature_dim)},
            centred,
            None,
        )
        features = torch.cat([point_features, image_features], dim=-1)
        detected = self.IAKD(centred, features)
        keypoint_features = self.GAFA(detected.features, detected.xyz, features, centred)
        reconstruction, delta = self.reconstructor(detected.xyz, keypoint_features)
        prior_points = centred if observed is None else observed - offset
        semantic_dim = self.prior.semantic_dim if self.prior.semantic else None
        context = run_component(
            self.prior,
            "prior",
            {"xyz": (batch, None, 3), "semantic": (batch, None, semantic_dim)},
            prior_points,
            category,
        )
        keypoint_features = run_component(
            self.fusion,
            "fusion",
            {"output": tuple(keypoint_features.shape)},
            detected.xyz,
            keypoint_features,
            context.xyz,
            context.semantic,
        )
        nocs = self.nocs_predictor(keypoint_features, category)
        rotation, translation, size = self.estimator(detected.xyz, nocs, keypoint_features)
        return NetworkOutput(
            keypoints=detected.xyz + offset,
            keypoint_nocs=nocs,
            reconstruction=reconstruction + offset,
            reconstruction_delta=delta,
            rotation=rotation,
            translation=translation + center,
            size=size,
            heatmap=detected.heatmap,
        )
