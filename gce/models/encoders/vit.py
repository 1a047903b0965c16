"""A DINOv2-architecture Vision Transformer in pure PyTorch (no timm, torchvision or hub).

The module tree and parameter names are those of ``facebookresearch/dinov2``'s
``DinoVisionTransformer`` (``cls_token``, ``pos_embed``, ``patch_embed.proj``,
``blocks.<i>.{norm1, attn.qkv, attn.proj, ls1.gamma, norm2, mlp.fc1, mlp.fc2, ls2.gamma}``,
``norm``), so an official checkpoint loads without renaming; only the unused ``mask_token`` is
left out. Position embeddings are interpolated bicubically to the input's patch grid exactly as
DINOv2 does (``interpolate_offset = 0.1``: a scale factor of ``(grid + 0.1) / table``);
``interpolate_offset = 0`` gives the size-based resize of transformers' ``Dinov2Model``
(docs/reference-behaviour.md#dinov2-position-table-resize).

Besides the usual outputs, :meth:`VisionTransformer.forward_tokens` returns per-patch tokens of
the types GCE-Pose and AG-Pose use (docs/reference-behaviour.md#token-types; GCE-Pose appendix, key
vs value):

- ``prenorm``: the last block's output before the final LayerNorm (DINOv2's ``x_prenorm``,
  AG-Pose's choice);
- ``normed``: after the final LayerNorm (``x_norm_patchtokens``);
- ``key`` / ``value``: the key / value projections of the last block's attention layer, heads
  concatenated (the ``qkv`` Linear's second / third third).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable
from typing import Any, cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

TOKEN_TYPES: tuple[str, ...] = ("prenorm", "normed", "key", "value")
"""Per-patch token types a :class:`VisionTransformer` exposes."""


@dataclasses.dataclass(frozen=True)
class ViTArch:
    """Architecture of a DINOv2-style ViT (the ``vit_small/base/large`` constructors' arguments).

    Attributes:
        embed_dim: Token width C.
        depth: Number of transformer blocks.
        num_heads: Attention heads (C must be divisible by it).
        patch_size: Side of a square patch in pixels.
        image_size: Side of the image the position-embedding table was made for; the table holds
            ``(image_size // patch_size) ** 2`` patch positions plus the CLS position (DINOv2:
            518 -> 37 x 37).
        mlp_ratio: MLP hidden width as a multiple of C.
        in_channels: Input image channels.
        layerscale_init: Initial LayerScale value (DINOv2 hub models: 1.0; the checkpoint
            overwrites it).
        qkv_bias: Whether the qkv projection has a bias (DINOv2: yes).
        layer_norm_eps: LayerNorm epsilon (DINOv2: 1e-6).
        interpolate_offset: DINOv2's position-embedding resize kludge: the bicubic scale factor
            is ``(grid + offset) / table``. 0.1 reproduces the official models (and AG-Pose);
            0 resizes to the grid size directly, like transformers' ``Dinov2Model``.
        interpolate_antialias: Antialiased bicubic resize (DINOv2 hub models: off).
    """

    embed_dim: int = 384
    depth: int = 12
    num_heads: int = 6
    patch_size: int = 14
    image_size: int = 518
    mlp_ratio: float = 4.0
    in_channels: int = 3
    layerscale_init: float = 1.0
    qkv_bias: bool = True
    layer_norm_eps: float = 1e-6
    interpolate_offset: float = 0.1
    interpolate_antialias: bool = False

    @property
    def table_grid(self) -> int:
        """Side of the position-embedding table in patches."""
        return self.image_size // self.patch_size


class PatchEmbed(nn.Module):
    """Non-overlapping patches -> tokens with one strided convolution (``patch_embed.proj``)."""

    def __init__(self, in_channels: int, embed_dim: int, patch_size: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(in_channels, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> Tensor:
        """Map ``(B, in, H, W)`` to ``(B, (H/p)(W/p), C)`` in row-major patch order."""
        return self.proj(x).flatten(2).transpose(1, 2)


class Attention(nn.Module):
    """Multi-head self-attention with a fused ``qkv`` Linear (rows: q, k, v; each head-major)."""

    def __init__(self, dim: int, num_heads: int, qkv_bias: bool) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"embed_dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=qkv_bias)
        self.proj = nn.Linear(dim, dim)

    def key_value(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Return the key and value projections ``(B, N, C)`` (heads concatenated) of ``x``."""
        _, k, v = self.qkv(x).chunk(3, dim=-1)
        return k, v

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Return the attention output and the key / value projections, each ``(B, N, C)``."""
        B, N, C = x.shape
        q, k, v = self.qkv(x).chunk(3, dim=-1)

        def heads(t: Tensor) -> Tensor:
            return t.reshape(B, N, self.num_heads, C // self.num_heads).transpose(1, 2)

        out = F.scaled_dot_product_attention(heads(q), heads(k), heads(v))
        return self.proj(out.transpose(1, 2).reshape(B, N, C)), k, v


class LayerScale(nn.Module):
    """Per-channel residual-branch scale (``ls*.gamma``)."""

    def __init__(self, dim: int, init_value: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_value)))

    def forward(self, x: Tensor) -> Tensor:
        """Scale the channels of ``x``."""
        return x * self.gamma


class Mlp(nn.Module):
    """Two-layer GELU MLP (``mlp.fc1``, ``mlp.fc2``)."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        """Apply the MLP to the last dimension."""
        return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
    """Pre-norm transformer block: ``x + ls1(attn(norm1(x)))`` then ``x + ls2(mlp(norm2(x)))``."""

    def __init__(self, arch: ViTArch) -> None:
        super().__init__()
        dim = arch.embed_dim
        self.norm1 = nn.LayerNorm(dim, eps=arch.layer_norm_eps)
        self.attn = Attention(dim, arch.num_heads, arch.qkv_bias)
        self.ls1 = LayerScale(dim, arch.layerscale_init)
        self.norm2 = nn.LayerNorm(dim, eps=arch.layer_norm_eps)
        self.mlp = Mlp(dim, int(dim * arch.mlp_ratio))
        self.ls2 = LayerScale(dim, arch.layerscale_init)

    def forward_with_kv(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Return the block output and its attention's key / value projections."""
        attn, k, v = self.attn(self.norm1(x))
        x = x + self.ls1(attn)
        return x + self.ls2(self.mlp(self.norm2(x))), k, v

    def forward(self, x: Tensor) -> Tensor:
        """Apply the block to tokens ``(B, N, C)``."""
        return self.forward_with_kv(x)[0]


class VisionTransformer(nn.Module):
    """DINOv2's ``DinoVisionTransformer`` (no register tokens, MLP FFN) with named token outputs.

    Args:
        arch: The architecture.
    """

    def __init__(self, arch: ViTArch) -> None:
        super().__init__()
        self.arch = arch
        dim = arch.embed_dim
        self.patch_size = arch.patch_size
        self.embed_dim = dim
        self.patch_embed = PatchEmbed(arch.in_channels, dim, arch.patch_size)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, arch.table_grid**2 + 1, dim))
        self.blocks = nn.ModuleList([Block(arch) for _ in range(arch.depth)])
        self.norm = nn.LayerNorm(dim, eps=arch.layer_norm_eps)

    def interpolate_pos_encoding(self, grid_h: int, grid_w: int) -> Tensor:
        """Position embeddings ``(1, 1 + grid_h * grid_w, C)`` for a ``grid_h x grid_w`` patch grid.

        Bicubic resize of the table (in float32), as DINOv2's ``interpolate_pos_encoding``.
        """
        table = self.pos_embed.shape[1] - 1
        side = math.isqrt(table)
        if side * side != table:
            raise ValueError(f"pos_embed holds {table} patch positions, not a square grid")
        if grid_h == side and grid_w == side:
            return self.pos_embed
        pos = self.pos_embed.float()
        patch_pos = pos[:, 1:].reshape(1, side, side, -1).permute(0, 3, 1, 2)
        offset = self.arch.interpolate_offset
        resize: dict[str, Any]
        if offset:
            resize = {"scale_factor": ((grid_h + offset) / side, (grid_w + offset) / side)}
        else:
            resize = {"size": (grid_h, grid_w)}
        patch_pos = F.interpolate(
            patch_pos, mode="bicubic", antialias=self.arch.interpolate_antialias, **resize
        )
        if patch_pos.shape[-2:] != (grid_h, grid_w):
            raise ValueError(
                f"position-embedding resize gave {tuple(patch_pos.shape[-2:])}, "
                f"expected {(grid_h, grid_w)}"
            )
        patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(1, grid_h * grid_w, -1)
        return torch.cat((pos[:, :1], patch_pos), dim=1).to(self.pos_embed.dtype)

    def prepare_tokens(self, images: Tensor) -> tuple[Tensor, tuple[int, int]]:
        """Patch-embed ``(B, in, H, W)`` images, prepend CLS, add position embeddings.

        Returns:
            Tokens ``(B, 1 + h * w, C)`` and the patch grid ``(h, w)``.

        Raises:
            ValueError: If H or W is not a multiple of the patch size.
        """
        _, _, H, W = images.shape
        p = self.patch_size
        if H % p or W % p:
            raise ValueError(f"image size {H}x{W} is not a multiple of the patch size {p}")
        grid = (H // p, W // p)
        x = self.patch_embed(images)
        x = torch.cat((self.cls_token.expand(x.shape[0], -1, -1), x), dim=1)
        return x + self.interpolate_pos_encoding(*grid), grid

    def forward_tokens(
        self, images: Tensor, token_types: Iterable[str] = ("prenorm",)
    ) -> tuple[dict[str, Tensor], tuple[int, int]]:
        """Per-patch tokens of the requested types (CLS dropped).

        Only what the requested types need is computed: ``key`` / ``value`` alone skip the last
        block's attention and MLP.

        Args:
            images: ``(B, in_channels, H, W)``, H and W multiples of the patch size.
            token_types: Any of :data:`TOKEN_TYPES`.

        Returns:
            ``{type: (B, h * w, C)}`` in row-major patch order, and the grid ``(h, w)``.
        """
        wanted = set(token_types)
        unknown = wanted - set(TOKEN_TYPES)
        if unknown:
            raise ValueError(f"unknown token types {sorted(unknown)}; known: {TOKEN_TYPES}")
        x, grid = self.prepare_tokens(images)
        for block in self.blocks[:-1]:
            x = block(x)
        last = cast(Block, self.blocks[-1])
        out: dict[str, Tensor] = {}
        if wanted & {"prenorm", "normed"}:
            x, k, v = last.forward_with_kv(x)
            if "prenorm" in wanted:
                out["prenorm"] = x[:, 1:]
            if "normed" in wanted:
                out["normed"] = self.norm(x)[:, 1:]
        elif wanted:
            k, v = last.attn.key_value(last.norm1(x))
        if "key" in wanted:
            out["key"] = k[:, 1:]
        if "value" in wanted:
            out["value"] = v[:, 1:]
        return out, grid

    def forward_feature_maps(
        self, images: Tensor, token_types: Iterable[str] = ("prenorm",)
    ) -> dict[str, Tensor]:
        """Like :meth:`forward_tokens`, reshaped to feature maps ``(B, C, h, w)``."""
        tokens, (h, w) = self.forward_tokens(images, token_types)
        return {
            name: t.transpose(1, 2).reshape(t.shape[0], t.shape[2], h, w)
            for name, t in tokens.items()
        }

    def forward(self, images: Tensor) -> Tensor:
        """Return all tokens after the final norm, ``(B, 1 + h * w, C)`` (CLS first)."""
        x, _ = self.prepare_tokens(images)
        for block in self.blocks:
            x = block(x)
        return self.norm(x)


@torch.no_grad()
def init_random_(model: VisionTransformer, seed: int) -> VisionTransformer:
    """Fill ``model`` with seeded random weights, independent of torch's global RNG.

    DINOv2's own initialisation: N(0, 0.02) for Linear / patch weights and the position table
    (DINOv2's ``trunc_normal_(std=0.02)`` truncates at +-2 absolute, i.e. 100 sigma, so plain
    normal samples are the same distribution), zero biases, CLS ~ N(0, 1e-6), LayerNorm at
    identity, LayerScale at ``arch.layerscale_init``.

    Args:
        model: The ViT to overwrite in place (a meta-device model is materialised on CPU).
        seed: Seed of the private generator.

    Returns:
        ``model``.
    """
    if any(p.is_meta for p in model.parameters()):
        model.to_empty(device="cpu")
    gen = torch.Generator().manual_seed(seed)
    for name, param in model.named_parameters():
        if name.endswith("gamma"):
            param.fill_(model.arch.layerscale_init)
        elif name == "cls_token":
            param.copy_(torch.randn(param.shape, generator=gen) * 1e-6)
        elif ".norm" in name or name.startswith("norm."):
            param.fill_(1.0 if name.endswith("weight") else 0.0)
        elif name.endswith("bias"):
            param.zero_()
        else:
            param.copy_(torch.randn(param.shape, generator=gen) * 0.02)
    return model


def random_vit(arch: ViTArch, seed: int) -> VisionTransformer:
    """Build a ViT of ``arch`` with seeded random weights (no throw-away default init)."""
    with torch.device("meta"):
        model = VisionTransformer(arch)
    return init_random_(model, seed)


VITS14 = ViTArch(embed_dim=384, depth=12, num_heads=6)
VITB14 = ViTArch(embed_dim=768, depth=12, num_heads=12)
VITL14 = ViTArch(embed_dim=1024, depth=24, num_heads=16)
DINOV2_ARCHS: dict[str, ViTArch] = {"vits14": VITS14, "vitb14": VITB14, "vitl14": VITL14}
"""The DINOv2 hub models gce supports (``dinov2_<variant>``, no register tokens)."""
