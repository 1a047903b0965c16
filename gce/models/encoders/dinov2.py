"""DINOv2 image encoders (``dinov2_vits14``, ``dinov2_vitb14``, ``dinov2_vitl14``) from local files.

Paper §3.1 and docs/reference-behaviour.md#image-features: a frozen DINOv2 ViT gives per-patch
features. AG-Pose loads it
with ``torch.hub`` inside its constructor (a download); gce builds the same network
(:mod:`gce.models.encoders.vit`) and reads the weights from a local file in either published
format:

- the official checkpoint (``dinov2_vits14_pretrain.pth`` from the facebookresearch/dinov2
  release; keys ``cls_token``, ``pos_embed``, ``blocks.<i>.attn.qkv.weight``, ...), read with
  ``torch.load(weights_only=True)``;
- the Hugging Face model (``facebook/dinov2-small`` ``model.safetensors``; transformers'
  ``Dinov2Model`` key names, both the published ``attention.attention.query`` spelling and
  transformers 5's ``attention.q_proj``).

The path comes from the recipe (``weights``) or the ``GCE_DINOV2_WEIGHTS`` environment variable;
a directory is searched for the variant's official file name, then ``model.safetensors``.
Nothing is ever downloaded.

Token types (recipe key ``token_type`` and the pipeline's ``observation_tokens`` /
``prototype_tokens``): ``prenorm`` (AG-Pose), ``normed``, ``key``, ``value`` (GCE-Pose appendix:
value features for the observation, key features for the semantic prototype).
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, ClassVar, Literal

import torch
from torch import Tensor

from gce.config.schema import AT_LEAST_ONE, NON_NEGATIVE, bounded
from gce.errors import UserError
from gce.models.encoders.vit import (
    DINOV2_ARCHS,
    TOKEN_TYPES,
    VisionTransformer,
    random_vit,
)
from gce.models.interfaces import ImageEncoder

WEIGHTS_ENV = "GCE_DINOV2_WEIGHTS"
"""Environment variable naming the DINOv2 checkpoint file (or a folder holding it)."""

_HF_MODEL_IDS = {
    "vits14": "facebook/dinov2-small",
    "vitb14": "facebook/dinov2-base",
    "vitl14": "facebook/dinov2-large",
}
_OFFICIAL_URL = "https://dl.fbaipublicfiles.com/dinov2/dinov2_{v}/dinov2_{v}_pretrain.pth"
_IGNORED_KEYS = ("mask_token",)  # pretraining-only parameter, unused at inference

TokenType = Literal["prenorm", "normed", "key", "value"]


class ViTTokenEncoder(ImageEncoder):
    """Shared ``forward`` of the ViT-based image encoders: token-type selection and frozen state.

    Subclasses set ``self.vit`` (a :class:`VisionTransformer`) and call :meth:`_finish_init`.
    """

    token_types = TOKEN_TYPES
    vit: VisionTransformer

    def _finish_init(self, frozen: bool) -> None:
        self.out_dim = self.vit.embed_dim
        self.patch_size = self.vit.patch_size
        self.in_channels = self.vit.arch.in_channels
        if frozen:
            self.vit.requires_grad_(False)

    def resolve_token_type(self, token_type: str | None) -> str:
        """Return ``token_type`` (or the configured default) after checking it is known.

        Raises:
            UserError: For a token type this encoder does not expose.
        """
        name = self.config.token_type if token_type is None else token_type
        if name not in self.token_types:
            raise UserError(
                f"image encoder {type(self).__name__} has no token type {name!r}; it exposes "
                f"{', '.join(self.token_types)}. Set token_type / observation_tokens / "
                "prototype_tokens in the recipe to one of them."
            )
        return name

    def encode(self, images: Tensor, token_types: Iterable[str]) -> dict[str, Tensor]:
        """Compute several token types in one pass.

        Args:
            images: ``(B, in_channels, H, W)``, H and W multiples of ``patch_size``.
            token_types: Names from :attr:`token_types`.

        Returns:
            ``{type: (B, out_dim, H // patch_size, W // patch_size)}``.

        Raises:
            UserError: For an unknown token type or an image size the patch grid does not fit.
        """
        names = [self.resolve_token_type(t) for t in token_types]
        if images.ndim != 4 or images.shape[1] != self.in_channels:
            raise UserError(
                f"{type(self).__name__} expects images (B, {self.in_channels}, H, W), got "
                f"{tuple(images.shape)}"
            )
        H, W = images.shape[-2:]
        if H % self.patch_size or W % self.patch_size:
            raise UserError(
                f"{type(self).__name__}: image size {H}x{W} is not a multiple of the patch size "
                f"{self.patch_size}; crop or resize to a multiple (AG-Pose uses 224x224)."
            )
        return self.vit.forward_feature_maps(images, names)

    def forward(self, images: Tensor, token_type: str | None = None) -> Tensor:
        """Encode images to one token type's feature map ``(B, out_dim, H/p, W/p)``.

        Args:
            images: ``(B, in_channels, H, W)`` ImageNet-normalised RGB, sides multiples of
                ``patch_size``.
            token_type: One of :attr:`token_types`; ``None`` uses ``config.token_type``.
        """
        name = self.resolve_token_type(token_type)
        return self.encode(images, [name])[name]


class DINOv2Encoder(ViTTokenEncoder):
    """DINOv2 ViT/14 image encoder loaded from a local checkpoint (base of the three variants).

    Build a variant through its registered subclass, e.g.
    ``DINOv2ViTS14(DINOv2ViTS14.Config(weights="dinov2_vits14_pretrain.pth"))``, or with
    :func:`build_dinov2`.

    Args:
        config: The variant's ``Config``.

    Raises:
        UserError: If no weights are configured (and ``allow_random_init`` is off), the file is
            missing or unreadable, or its keys / shapes do not match the variant.
    """

    variant: ClassVar[str] = ""

    @dataclasses.dataclass
    class Config:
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

    def __init__(self, config: Config) -> None:
        super().__init__(config)
        if self.variant not in DINOV2_ARCHS:
            raise TypeError("build a DINOv2 variant class (DINOv2ViTS14, ...), not the base")
        self.resolve_token_type(config.token_type)
        arch = dataclasses.replace(
            DINOV2_ARCHS[self.variant],
            image_size=config.pretrain_image_size,
            interpolate_offset=config.interpolate_offset,
        )
        path = resolve_weights_path(config.weights, self.variant)
        if path is None:
            if not config.allow_random_init:
                raise UserError(missing_weights_message(self.variant, None))
            self.vit = random_vit(arch, config.seed)
            self.pretrained = False
        else:
            state = convert_to_official(read_checkpoint(path), source=str(path))
            with torch.device("meta"):
                vit = VisionTransformer(arch)
            check_state_dict(state, vit, source=str(path), variant=self.variant)
            vit.load_state_dict(state, strict=True, assign=True)
            self.vit = vit
            self.pretrained = True
        self.weights_path = None if path is None else str(path)
        self._finish_init(config.frozen)


class DINOv2ViTS14(DINOv2Encoder):
    """DINOv2 ViT-S/14 (22 M params, width 384), frozen, from a local checkpoint."""

    variant = "vits14"

    @dataclasses.dataclass
    class Config(DINOv2Encoder.Config):
        """Recipe parameters of ``dinov2_vits14`` (see :class:`DINOv2Encoder.Config`)."""


class DINOv2ViTB14(DINOv2Encoder):
    """DINOv2 ViT-B/14 (87 M params, width 768), frozen, from a local checkpoint."""

    variant = "vitb14"

    @dataclasses.dataclass
    class Config(DINOv2Encoder.Config):
        """Recipe parameters of ``dinov2_vitb14`` (see :class:`DINOv2Encoder.Config`)."""


class DINOv2ViTL14(DINOv2Encoder):
    """DINOv2 ViT-L/14 (304 M params, width 1024), frozen, from a local checkpoint."""

    variant = "vitl14"

    @dataclasses.dataclass
    class Config(DINOv2Encoder.Config):
        """Recipe parameters of ``dinov2_vitl14`` (see :class:`DINOv2Encoder.Config`)."""


VARIANT_CLASSES: dict[str, type[DINOv2Encoder]] = {
    "vits14": DINOv2ViTS14,
    "vitb14": DINOv2ViTB14,
    "vitl14": DINOv2ViTL14,
}


def build_dinov2(variant: str = "vits14", **config: Any) -> DINOv2Encoder:
    """Build a DINOv2 encoder by variant name.

    Example: ``build_dinov2("vits14", allow_random_init=True)`` gives a random ViT-S/14 for
    timing (when ``GCE_DINOV2_WEIGHTS`` is unset).

    Args:
        variant: ``"vits14"``, ``"vitb14"`` or ``"vitl14"``.
        **config: Fields of :class:`DINOv2Encoder.Config`.
    """
    cls = VARIANT_CLASSES[variant]
    return cls(cls.Config(**config))


# ----------------------------------------------------------------------------- weights files


def missing_weights_message(variant: str, path: Path | None) -> str:
    """Explain where to get the ``variant`` weights and how to point gce at them."""
    what = (
        f"the DINOv2 weights file {path} does not exist"
        if path is not None
        else f"no DINOv2 weights are configured for dinov2_{variant}"
    )
    return (
        f"{what}. gce never downloads weights. Get either the official checkpoint "
        f"{_OFFICIAL_URL.format(v=variant)} or model.safetensors of the Hugging Face model "
        f"{_HF_MODEL_IDS[variant]}, then set the encoder's `weights: /path/to/file` in the "
        f"recipe or export {WEIGHTS_ENV}=/path/to/file (a folder holding the file also works)."
    )


def resolve_weights_path(weights: str | None, variant: str) -> Path | None:
    """Return the checkpoint file named by ``weights`` or ``$GCE_DINOV2_WEIGHTS``.

    A folder is searched for ``dinov2_<variant>_pretrain.pth``, then ``model.safetensors``.

    Returns:
        The file, or ``None`` when neither the argument nor the variable is set.

    Raises:
        UserError: If the named file or folder does not exist or holds no checkpoint.
    """
    raw = weights if weights else os.environ.get(WEIGHTS_ENV) or None
    if raw is None:
        return None
    path = Path(raw).expanduser()
    if path.is_dir():
        for name in (f"dinov2_{variant}_pretrain.pth", "model.safetensors"):
            if (path / name).is_file():
                return path / name
        raise UserError(
            f"DINOv2 weights folder {path} holds neither dinov2_{variant}_pretrain.pth nor "
            f"model.safetensors. {missing_weights_message(variant, None)}"
        )
    if not path.is_file():
        raise UserError(missing_weights_message(variant, path))
    return path


def read_checkpoint(path: Path) -> dict[str, Tensor]:
    """Read a flat tensor state dict from a ``.safetensors`` file or a torch checkpoint.

    Torch files are read with ``weights_only=True``; a ``{"model": ...}`` / ``{"state_dict":
    ...}`` wrapper is unwrapped.

    Raises:
        UserError: If the file cannot be parsed or holds no tensor mapping.
    """
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            state: Any = load_file(str(path), device="cpu")
        else:
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise UserError(
            f"cannot read DINOv2 weights {path}: {type(exc).__name__}: {exc}. Expected the "
            "official .pth checkpoint or a Hugging Face model.safetensors."
        ) from exc
    for wrapper in ("model", "state_dict"):
        if isinstance(state, Mapping) and isinstance(state.get(wrapper), Mapping):
            state = state[wrapper]
    if not isinstance(state, Mapping) or not all(isinstance(v, Tensor) for v in state.values()):
        raise UserError(f"DINOv2 weights {path} do not hold a flat mapping of names to tensors")
    return dict(state)


_HF_LAYER = re.compile(r"^encoder\.layer\.(\d+)\.(.+)$")
_HF_LAYER_PARTS = {
    "norm1": "norm1",
    "norm2": "norm2",
    "mlp.fc1": "mlp.fc1",
    "mlp.fc2": "mlp.fc2",
    "attention.output.dense": "attn.proj",  # transformers < 5 (the published files)
    "attention.o_proj": "attn.proj",  # transformers >= 5
}
_HF_QKV = {
    "attention.attention.query": 0,
    "attention.attention.key": 1,
    "attention.attention.value": 2,
    "attention.q_proj": 0,
    "attention.k_proj": 1,
    "attention.v_proj": 2,
}
_HF_TOP = {
    "embeddings.cls_token": "cls_token",
    "embeddings.mask_token": "mask_token",
    "embeddings.position_embeddings": "pos_embed",
    "embeddings.patch_embeddings.projection.weight": "patch_embed.proj.weight",
    "embeddings.patch_embeddings.projection.bias": "patch_embed.proj.bias",
    "layernorm.weight": "norm.weight",
    "layernorm.bias": "norm.bias",
}


def _is_hf(state: Mapping[str, Tensor]) -> bool:
    return any(k.startswith(("embeddings.", "encoder.layer.")) for k in state)


def convert_to_official(state: Mapping[str, Tensor], source: str = "") -> dict[str, Tensor]:
    """Return ``state`` with official DINOv2 key names, float32, without ignored keys.

    Hugging Face keys (optionally under a ``dinov2.`` prefix) are renamed and the separate
    query / key / value Linears fused into ``qkv`` (rows q, k, v, as DINOv2 lays them out).
    Official keys pass through.

    Args:
        state: A checkpoint's tensors.
        source: The file name, for error messages.

    Raises:
        UserError: For a Hugging Face key with no DINOv2 counterpart (e.g. SwiGLU or register
            tokens) or an incomplete q / k / v triple.
    """
    state = {k.removeprefix("dinov2."): v for k, v in state.items()}
    if not _is_hf(state):
        out = dict(state)
    else:
        out = {}
        qkv: dict[str, list[Tensor | None]] = {}
        for key, value in state.items():
            if key in _HF_TOP:
                out[_HF_TOP[key]] = value
                continue
            match = _HF_LAYER.match(key)
            if match is None:
                raise UserError(_unknown_hf_key(key, source))
            index, rest = match.groups()
            part, _, leaf = rest.rpartition(".")
            if part in ("layer_scale1", "layer_scale2") and leaf == "lambda1":
                out[f"blocks.{index}.ls{part[-1]}.gamma"] = value
            elif part in _HF_LAYER_PARTS:
                out[f"blocks.{index}.{_HF_LAYER_PARTS[part]}.{leaf}"] = value
            elif part in _HF_QKV:
                slot = qkv.setdefault(f"blocks.{index}.attn.qkv.{leaf}", [None, None, None])
                slot[_HF_QKV[part]] = value
            else:
                raise UserError(_unknown_hf_key(key, source))
        for key, parts in qkv.items():
            if any(p is None for p in parts):
                raise UserError(
                    f"DINOv2 weights {source}: {key} lacks one of its query / key / value "
                    "tensors; the file is incomplete."
                )
            out[key] = torch.cat(parts, dim=0)  # type: ignore[arg-type]
    return {k: v.float().contiguous() for k, v in out.items() if k not in _IGNORED_KEYS}


def _unknown_hf_key(key: str, source: str) -> str:
    return (
        f"DINOv2 weights {source}: key {key!r} has no counterpart in gce's DINOv2 ViT "
        "(supported: the ViT-S/B/L/14 models without register tokens and with the MLP FFN, "
        "e.g. facebook/dinov2-small)."
    )


def check_state_dict(
    state: Mapping[str, Tensor], model: torch.nn.Module, source: str, variant: str
) -> None:
    """Check ``state`` has exactly ``model``'s keys and shapes; name the first mismatch.

    Raises:
        UserError: For the first missing, unexpected or wrongly shaped key, with a hint at the
            variant the file seems to hold.
    """
    expected = model.state_dict()
    hint = _variant_hint(state, expected, variant)
    for key, ref in expected.items():
        if key not in state:
            raise UserError(
                f"DINOv2 weights {source} lack key {key!r} expected by dinov2_{variant}.{hint}"
            )
        if tuple(state[key].shape) != tuple(ref.shape):
            raise UserError(
                f"DINOv2 weights {source}: key {key!r} has shape {tuple(state[key].shape)}, "
                f"dinov2_{variant} expects {tuple(ref.shape)}.{hint}"
            )
    for key in state:
        if key not in expected:
            extra = (
                " Register-token models (dinov2_*_reg) are not supported."
                if "register" in key
                else ""
            )
            raise UserError(
                f"DINOv2 weights {source} hold unexpected key {key!r} for "
                f"dinov2_{variant}.{extra}{hint}"
            )


def _variant_hint(state: Mapping[str, Tensor], expected: Mapping[str, Tensor], variant: str) -> str:
    cls = state.get("cls_token")
    width = None if cls is None else cls.shape[-1]
    for name, arch in DINOV2_ARCHS.items():
        if arch.embed_dim == width and name != variant:
            return f" The file looks like dinov2_{name} (width {width}): use that encoder."
    pos = state.get("pos_embed")
    if pos is not None and pos.ndim == 3 and pos.shape[1] != expected["pos_embed"].shape[1]:
        side = round((pos.shape[1] - 1) ** 0.5)
        return f" Its position table is {side} x {side}: set pretrain_image_size: {side * 14}."
    return ""
