"""Torch-free configs and specs of the built-in encoders (``gce.encoders``).

- ``pointnet2_msg``: PointNet++ MSG as AG-Pose configures it (``model/pointnet2/``), paper §3.3;
- ``dinov2_vits14`` / ``vitb14`` / ``vitl14``: frozen DINOv2 image encoders (paper §3.1);
- ``vit_demo`` and ``synthcat_parts``: the demo encoders, neither pretrained.

The implementations live in :mod:`gce.models.encoders` and are imported only to build them.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

from gce.config.schema import AT_LEAST_ONE, NON_NEGATIVE, POSITIVE, bounded
from gce.registry import PLUGIN_API_VERSION, PluginSpec, Width

Layout = Literal["channels_last", "conv2d"]
TokenType = Literal["prenorm", "normed", "key", "value"]
FpsTieRule = Literal["kernel", "lowest_index"]
FPS_TIE_RULES: tuple[str, ...] = ("kernel", "lowest_index")
"""FPS tie rules (:mod:`gce.geometry.pointops`, *FPS tie rule*; it checks they agree)."""
TOKEN_TYPES: tuple[str, ...] = ("prenorm", "normed", "key", "value")
"""Per-patch token types of the ViT encoders (:mod:`gce.models.encoders.vit`)."""

_API = f">={PLUGIN_API_VERSION.split('.')[0]}"


@dataclasses.dataclass
class PointNet2MSGConfig:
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
                f"fps_tie_rule must be one of {', '.join(FPS_TIE_RULES)}, got {self.fps_tie_rule!r}"
            )
        if any(not widths or min(widths) < 1 for widths in self.fp_mlps):
            problems.append("fp_mlps: every MLP needs positive widths")
        if self.in_features < 0 or (not self.use_xyz and self.in_features == 0):
            problems.append("in_features must be >= 0, and > 0 when use_xyz is false")
        if problems:
            raise ValueError("invalid PointNet2MSG config: " + "; ".join(problems))

    @classmethod
    def tiny(cls, **overrides: Any) -> PointNet2MSGConfig:
        """A two-level network of a few thousand parameters, for tests and demos."""
        fields: dict[str, Any] = {
            "npoints": (32, 8),
            "radii": ((0.05, 0.1), (0.1, 0.2)),
            "nsamples": ((4, 8), (4, 8)),
            "sa_mlps": (((8, 16), (8, 16)), ((16, 16), (16, 16))),
            "fp_mlps": ((16, 16), (32,)),
        }
        return cls(**{**fields, **overrides})


@dataclasses.dataclass
class DINOv2Config:
    """Recipe parameters of a DINOv2 encoder.

    Attributes:
        weights: Path to the checkpoint: the official ``dinov2_<variant>_pretrain.pth`` or a
            Hugging Face ``model.safetensors`` (or a folder holding one). ``None`` reads
            the ``GCE_DINOV2_WEIGHTS`` environment variable.
        token_type: Token type ``forward`` returns when the caller names none.
        frozen: Freeze all ViT parameters (AG-Pose and GCE-Pose keep DINOv2 frozen).
        pretrain_image_size: Image side the checkpoint's position table was trained at
            (518 for every released DINOv2: a 37 x 37 table). Inputs of any multiple of 14
            work; the table is interpolated to their patch grid.
        interpolate_offset: DINOv2's position-resize offset: 0.1 reproduces the official
            models (what AG-Pose ran); 0 matches transformers' ``Dinov2Model``.
        allow_random_init: Without weights, build random (seeded, not pretrained) weights
            instead of failing: for tests and timing only.
        seed: Seed of the random weights when ``allow_random_init`` applies.
    """

    weights: str | None = None
    token_type: TokenType = "prenorm"
    frozen: bool = True
    pretrain_image_size: int = bounded(518, AT_LEAST_ONE)
    interpolate_offset: float = bounded(0.1, NON_NEGATIVE)
    allow_random_init: bool = False
    seed: int = bounded(0, NON_NEGATIVE)


@dataclasses.dataclass
class RandomViTDemoConfig:
    """Recipe parameters of ``vit_demo``.

    Attributes:
        token_type: Token type ``forward`` returns when the caller names none.
        embed_dim: Token width (``out_dim``).
        depth: Transformer blocks.
        num_heads: Attention heads.
        image_size: Crop side the position table is made for (other multiples of 14 are
            interpolated, as in DINOv2).
        seed: Seed of the random weights.
        frozen: Keep the random weights fixed (the point of the demo: a stand-in for a
            frozen foundation model).
    """

    token_type: TokenType = "prenorm"
    embed_dim: int = bounded(96, AT_LEAST_ONE)
    depth: int = bounded(4, AT_LEAST_ONE)
    num_heads: int = bounded(3, AT_LEAST_ONE)
    image_size: int = bounded(224, AT_LEAST_ONE)
    seed: int = bounded(0, NON_NEGATIVE)
    frozen: bool = True


@dataclasses.dataclass
class SynthCatPartsConfig:
    """Recipe parameters of ``synthcat_parts``.

    Attributes:
        num_parts: Number of part ids, background included (ids 0 .. num_parts - 1).
        dim: Embedding width (``out_dim``).
        patch_size: Output stride, as a ViT patch (14 gives DINOv2's 16 x 16 grid at 224).
        seed: Seed of the embedding table and the key / value maps.
        token_type: Token type ``forward`` returns when the caller names none.
    """

    num_parts: int = bounded(32, AT_LEAST_ONE)
    dim: int = bounded(64, AT_LEAST_ONE)
    patch_size: int = bounded(14, AT_LEAST_ONE)
    seed: int = bounded(0, NON_NEGATIVE)
    token_type: TokenType = "prenorm"


@dataclasses.dataclass
class DINOv2ViTS14Config(DINOv2Config):
    """Recipe parameters of ``dinov2_vits14`` (see :class:`DINOv2Config`)."""


@dataclasses.dataclass
class DINOv2ViTB14Config(DINOv2Config):
    """Recipe parameters of ``dinov2_vitb14`` (see :class:`DINOv2Config`)."""


@dataclasses.dataclass
class DINOv2ViTL14Config(DINOv2Config):
    """Recipe parameters of ``dinov2_vitl14`` (see :class:`DINOv2Config`)."""


_ENCODERS = "gce.models.encoders"

POINTNET2_MSG = PluginSpec(
    PointNet2MSGConfig,
    f"{_ENCODERS}.pointnet2:PointNet2MSG",
    "point_encoder",
    plugin_api=_API,
    widths={
        "out_dim": Width(("fp_mlps",), lambda config: config.fp_mlps[0][-1]),
        "min_points": Width(("npoints",), lambda config: config.npoints[0]),
    },
    description="PointNet++ MSG point encoder (AG-Pose's configuration), pure PyTorch, any device.",
)


def _dinov2(config: type, variant: str, width: int, what: str) -> PluginSpec:
    return PluginSpec(
        config,
        f"{_ENCODERS}.dinov2:DINOv2ViT{variant}14",
        "image_encoder",
        plugin_api=_API,
        widths={"out_dim": Width((), lambda _: width), "patch_size": Width((), lambda _: 14)},
        traits={"token_types": TOKEN_TYPES, "input_key": "rgb"},
        description=f"DINOv2 ViT-{variant}/14 ({what}, width {width}), frozen, from a local "
        "checkpoint.",
    )


DINOV2_VITS14 = _dinov2(DINOv2ViTS14Config, "S", 384, "22 M params")
DINOV2_VITB14 = _dinov2(DINOv2ViTB14Config, "B", 768, "87 M params")
DINOV2_VITL14 = _dinov2(DINOv2ViTL14Config, "L", 1024, "304 M params")

VIT_DEMO = PluginSpec(
    RandomViTDemoConfig,
    f"{_ENCODERS}.demo:RandomViTDemo",
    "image_encoder",
    plugin_api=_API,
    widths={"out_dim": "embed_dim", "patch_size": Width((), lambda _: 14)},
    traits={"token_types": TOKEN_TYPES, "input_key": "rgb", "pretrained": False},
    description="NOT PRETRAINED: small DINOv2-shaped ViT with frozen seeded random weights "
    "(demo only).",
)

SYNTHCAT_PARTS = PluginSpec(
    SynthCatPartsConfig,
    f"{_ENCODERS}.demo:SynthCatPartsOracle",
    "image_encoder",
    plugin_api=_API,
    widths={"out_dim": "dim", "patch_size": "patch_size"},
    traits={"token_types": TOKEN_TYPES, "input_key": "parts", "pretrained": False},
    description="NOT PRETRAINED: SynthCat oracle that embeds the rendered part-id map with "
    "fixed vectors.",
)
