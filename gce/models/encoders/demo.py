"""Demo image encoders for machines without pretrained weights: NEITHER IS A PRETRAINED MODEL.

- ``vit_demo`` (:class:`RandomViTDemo`): a small DINOv2-architecture ViT with frozen, seeded
  *random* weights. It exposes the same token types as DINOv2 (``prenorm``, ``normed``, ``key``,
  ``value``), so every recipe switch of the real encoder works in the demo, and it runs the
  SynthCat demo on 2 CPU cores. Its features are random projections of the pixels: they carry
  colour and position, no learned semantics.
- ``synthcat_parts`` (:class:`SynthCatPartsOracle`): an oracle semantic encoder for SynthCat.
  It reads the rendered part-id map (batch key ``parts``) instead of RGB and embeds each part id
  with a fixed, non-learned, seeded vector: the category-consistent part semantics a foundation
  model gives on real images (paper §3.1, §3.3), so the demo can test whether the semantic path
  of GCE-Pose carries signal.

Both set ``pretrained = False``; runs report it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from gce.config.schema import AT_LEAST_ONE, NON_NEGATIVE, bounded
from gce.errors import UserError
from gce.models.encoders.dinov2 import TokenType, ViTTokenEncoder
from gce.models.encoders.vit import TOKEN_TYPES, ViTArch, random_vit
from gce.models.interfaces import ImageEncoder


class RandomViTDemo(ViTTokenEncoder):
    """NOT PRETRAINED: small DINOv2-shaped ViT with frozen seeded random weights (demo only)."""

    @dataclasses.dataclass
    class Config:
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

    pretrained = False

    def __init__(self, config: Config) -> None:
        super().__init__(config)
        self.resolve_token_type(config.token_type)
        arch = ViTArch(
            embed_dim=config.embed_dim,
            depth=config.depth,
            num_heads=config.num_heads,
            image_size=config.image_size,
        )
        self.vit = random_vit(arch, config.seed)
        self._finish_init(config.frozen)


class SynthCatPartsOracle(ImageEncoder):
    """NOT PRETRAINED: SynthCat oracle that embeds the rendered part-id map with fixed vectors.

    Input: ``images (B, 1, H, W)`` of integer part ids (float or int64; 0 = background, which
    gets its own embedding like any part), H and W multiples of ``patch_size``. Each patch's
    token is the mean of its pixels' part embeddings (the part histogram of the patch times a
    fixed table), like a ViT patch token describing the parts it covers.

    Token types mirror how a ViT's last layer relates them: ``prenorm`` is the mean embedding,
    ``normed`` its LayerNorm (no affine), and ``key`` / ``value`` are two *different* fixed
    orthogonal maps of ``normed`` -- as DINOv2's key and value are two linear maps of the same
    normalised token. So the key-vs-value ablation stays meaningful: the recipe switch really
    changes the features a stage sees (routing mistakes show), yet no type carries more part
    information than another (orthogonal maps are invertible and norm-preserving), so the oracle
    itself cannot favour either setting.
    """

    @dataclasses.dataclass
    class Config:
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

    in_channels = 1
    input_key = "parts"
    token_types = TOKEN_TYPES
    pretrained = False

    def __init__(self, config: Config) -> None:
        super().__init__(config)
        if config.num_parts < 1 or config.dim < 2 or config.patch_size < 1:
            raise UserError(
                f"synthcat_parts needs num_parts >= 1, dim >= 2, patch_size >= 1; got "
                f"{config.num_parts}, {config.dim}, {config.patch_size}"
            )
        self.out_dim = config.dim
        self.patch_size = config.patch_size
        gen = torch.Generator().manual_seed(config.seed)
        self.table: Tensor
        self.register_buffer(
            "table", _part_table(config.num_parts, config.dim, gen), persistent=False
        )
        self.key_map: Tensor
        self.register_buffer("key_map", _orthonormal(config.dim, config.dim, gen), persistent=False)
        self.value_map: Tensor
        self.register_buffer(
            "value_map", _orthonormal(config.dim, config.dim, gen), persistent=False
        )
        self._check_token_type(config.token_type)

    def _check_token_type(self, name: str) -> None:
        if name not in self.token_types:
            raise UserError(
                f"image encoder synthcat_parts has no token type {name!r}; it exposes "
                f"{', '.join(self.token_types)}. Set token_type / observation_tokens / "
                "prototype_tokens in the recipe to one of them."
            )

    def part_ids(self, images: Tensor) -> Tensor:
        """Validate a ``(B, 1, H, W)`` part-id map and return it as int64 ``(B, H, W)``.

        Raises:
            UserError: For a wrong shape, non-integer values (e.g. a bilinearly resized map:
                resize part maps with nearest-neighbour) or ids outside ``[0, num_parts)``.
        """
        p, P = self.patch_size, self.config.num_parts
        if images.ndim != 4 or images.shape[1] != 1:
            raise UserError(
                f"synthcat_parts expects the part-id map (B, 1, H, W) from batch key 'parts', "
                f"got shape {tuple(images.shape)}"
            )
        H, W = images.shape[-2:]
        if H % p or W % p:
            raise UserError(
                f"synthcat_parts: part map size {H}x{W} is not a multiple of the patch size {p}"
            )
        if images.is_floating_point() and not torch.equal(images, images.round()):
            raise UserError(
                "synthcat_parts: the part map holds non-integer values; part ids must be "
                "integers (resize part maps with nearest-neighbour, never bilinear)"
            )
        ids = images[:, 0].long()
        if ids.numel() and (int(ids.min()) < 0 or int(ids.max()) >= P):
            raise UserError(
                f"synthcat_parts: part ids span [{int(ids.min())}, {int(ids.max())}], outside "
                f"[0, {P}); raise num_parts in the recipe to more than the largest part id"
            )
        return ids

    def encode(self, images: Tensor, token_types: Iterable[str]) -> dict[str, Tensor]:
        """Compute several token types at once: ``{type: (B, dim, H / p, W / p)}``."""
        names = list(token_types)
        for name in names:
            self._check_token_type(name)
        ids = self.part_ids(images)
        B, H, W = ids.shape
        p, P = self.patch_size, self.config.num_parts
        h, w = H // p, W // p
        rows = torch.arange(H, device=ids.device) // p
        cols = torch.arange(W, device=ids.device) // p
        patch = (rows[:, None] * w + cols[None, :]).expand(B, H, W)
        batch = torch.arange(B, device=ids.device)[:, None, None]
        flat = ((batch * (h * w) + patch) * P + ids).flatten()
        counts = torch.bincount(flat, minlength=B * h * w * P).view(B, h * w, P)
        tokens = {"prenorm": (counts.to(self.table.dtype) / (p * p)) @ self.table}
        tokens["normed"] = F.layer_norm(tokens["prenorm"], (self.out_dim,), eps=1e-6)
        tokens["key"] = tokens["normed"] @ self.key_map.T
        tokens["value"] = tokens["normed"] @ self.value_map.T
        return {n: tokens[n].transpose(1, 2).reshape(B, self.out_dim, h, w) for n in names}

    def forward(self, images: Tensor, token_type: str | None = None) -> Tensor:
        """Embed part maps ``(B, 1, H, W)`` to ``(B, dim, H / p, W / p)`` tokens of one type."""
        name = self.config.token_type if token_type is None else token_type
        return self.encode(images, [name])[name]

    def example_inputs(self, batch_size: int = 2) -> tuple[Any, ...]:
        """A random part-id map (float ids) of 4 x 4 patches."""
        side = 4 * self.patch_size
        gen = torch.Generator().manual_seed(0)
        ids = torch.randint(0, self.config.num_parts, (batch_size, 1, side, side), generator=gen)
        return (ids.float(),)


def _part_table(num_parts: int, dim: int, gen: torch.Generator) -> Tensor:
    """Seeded part embeddings of norm sqrt(dim): orthogonal while ``num_parts <= dim``."""
    if num_parts <= dim:
        rows = _orthonormal(dim, dim, gen)[:num_parts]
    else:
        rows = F.normalize(torch.randn(num_parts, dim, generator=gen), dim=1)
    return rows * dim**0.5


def _orthonormal(rows: int, cols: int, gen: torch.Generator) -> Tensor:
    """A seeded ``(rows, cols)`` matrix with orthonormal columns (rows >= cols) or rows."""
    q, r = torch.linalg.qr(torch.randn(max(rows, cols), min(rows, cols), generator=gen))
    q = q * torch.sign(torch.diagonal(r))  # unique QR: deterministic across LAPACK builds
    return q if rows >= cols else q.T
