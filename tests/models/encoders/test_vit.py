"""DINOv2-architecture ViT: official key names, token types equal to transformers' Dinov2Model."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from gce.models.encoders.vit import (
    DINOV2_ARCHS,
    TOKEN_TYPES,
    VisionTransformer,
    ViTArch,
    init_random_,
)

transformers = pytest.importorskip("transformers")

TINY = ViTArch(embed_dim=64, depth=2, num_heads=2, image_size=56, interpolate_offset=0.0)


def random_hf_model(arch: ViTArch, seed: int = 0) -> torch.nn.Module:
    """A transformers Dinov2Model of ``arch`` with every parameter random (not the init)."""
    config = transformers.Dinov2Config(
        hidden_size=arch.embed_dim,
        num_hidden_layers=arch.depth,
        num_attention_heads=arch.num_heads,
        mlp_ratio=int(arch.mlp_ratio),
        patch_size=arch.patch_size,
        image_size=arch.image_size,
        layer_norm_eps=arch.layer_norm_eps,
        attn_implementation="eager",
    )
    model = transformers.Dinov2Model(config).eval()
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            noise = torch.randn(p.shape, generator=gen)
            if ("norm" in name and name.endswith("weight")) or "lambda1" in name:
                p.copy_(1.0 + 0.2 * noise)
            else:
                p.copy_(0.1 * noise)
    return model


def hf_to_official(sd: dict[str, torch.Tensor], depth: int) -> dict[str, torch.Tensor]:
    """Explicit map from transformers-5 Dinov2Model names to facebookresearch/dinov2 names."""
    out = {
        "cls_token": sd["embeddings.cls_token"],
        "pos_embed": sd["embeddings.position_embeddings"],
        "patch_embed.proj.weight": sd["embeddings.patch_embeddings.projection.weight"],
        "patch_embed.proj.bias": sd["embeddings.patch_embeddings.projection.bias"],
        "norm.weight": sd["layernorm.weight"],
        "norm.bias": sd["layernorm.bias"],
    }
    for i in range(depth):
        h, o = f"encoder.layer.{i}.", f"blocks.{i}."
        for leaf in ("weight", "bias"):
            out[o + f"norm1.{leaf}"] = sd[h + f"norm1.{leaf}"]
            out[o + f"norm2.{leaf}"] = sd[h + f"norm2.{leaf}"]
            out[o + f"attn.qkv.{leaf}"] = torch.cat(
                [sd[h + f"attention.{n}_proj.{leaf}"] for n in "qkv"]
            )
            out[o + f"attn.proj.{leaf}"] = sd[h + f"attention.o_proj.{leaf}"]
            out[o + f"mlp.fc1.{leaf}"] = sd[h + f"mlp.fc1.{leaf}"]
            out[o + f"mlp.fc2.{leaf}"] = sd[h + f"mlp.fc2.{leaf}"]
        out[o + "ls1.gamma"] = sd[h + "layer_scale1.lambda1"]
        out[o + "ls2.gamma"] = sd[h + "layer_scale2.lambda1"]
    return out


def hf_tokens(model: torch.nn.Module, images: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per-patch tokens of every type from transformers, via hooks on the last layer."""
    captured: dict[str, torch.Tensor] = {}
    last = model.encoder.layer[-1]
    hooks = [
        last.register_forward_hook(lambda m, i, o: captured.__setitem__("prenorm", o)),
        last.attention.k_proj.register_forward_hook(lambda m, i, o: captured.__setitem__("key", o)),
        last.attention.v_proj.register_forward_hook(
            lambda m, i, o: captured.__setitem__("value", o)
        ),
    ]
    with torch.no_grad():
        out = model(pixel_values=images)
    for h in hooks:
        h.remove()
    captured["normed"] = out.last_hidden_state
    prenorm = captured["prenorm"]
    captured["prenorm"] = prenorm[0] if isinstance(prenorm, tuple) else prenorm
    return {k: v[:, 1:] for k, v in captured.items()}


def official_keys(depth: int) -> set[str]:
    """State-dict keys of facebookresearch/dinov2's hub ViTs (block_chunks=0), minus mask_token."""
    keys = {"cls_token", "pos_embed", "patch_embed.proj.weight", "patch_embed.proj.bias"}
    keys |= {"norm.weight", "norm.bias"}
    for i in range(depth):
        for part in ("norm1", "attn.qkv", "attn.proj", "norm2", "mlp.fc1", "mlp.fc2"):
            keys |= {f"blocks.{i}.{part}.weight", f"blocks.{i}.{part}.bias"}
        keys |= {f"blocks.{i}.ls1.gamma", f"blocks.{i}.ls2.gamma"}
    return keys


def test_state_dict_uses_official_dinov2_key_names() -> None:
    vit = VisionTransformer(TINY)
    assert set(vit.state_dict()) == official_keys(TINY.depth)
    assert vit.pos_embed.shape == (1, 4 * 4 + 1, 64)


def test_parameter_counts_match_released_models() -> None:
    # facebookresearch/dinov2 hub models, minus the unused mask_token (embed_dim params)
    released = {"vits14": 22_056_576, "vitb14": 86_580_480, "vitl14": 304_368_640}
    with torch.device("meta"):
        for name, arch in DINOV2_ARCHS.items():
            n = sum(p.numel() for p in VisionTransformer(arch).parameters())
            assert n + arch.embed_dim == released[name]


@pytest.mark.parametrize("size", [(56, 56), (42, 70)])
def test_every_token_type_equals_transformers(size: tuple[int, int]) -> None:
    hf = random_hf_model(TINY)
    vit = VisionTransformer(TINY).eval()
    vit.load_state_dict(hf_to_official(hf.state_dict(), TINY.depth), strict=True)
    images = torch.randn(2, 3, *size, generator=torch.Generator().manual_seed(1))
    ref = hf_tokens(hf, images)
    with torch.no_grad():
        ours, grid = vit.forward_tokens(images, TOKEN_TYPES)
    assert grid == (size[0] // 14, size[1] // 14)
    for name in TOKEN_TYPES:
        assert ours[name].shape == (2, grid[0] * grid[1], 64)
        torch.testing.assert_close(ours[name], ref[name], atol=1e-5, rtol=1e-5, msg=name)


def test_key_value_alone_equal_full_pass_and_maps_are_row_major() -> None:
    vit = init_random_(VisionTransformer(TINY), seed=3).eval()
    images = torch.randn(1, 3, 42, 56)
    with torch.no_grad():
        full, _ = vit.forward_tokens(images, TOKEN_TYPES)
        kv, _ = vit.forward_tokens(images, ("key", "value"))
        maps = vit.forward_feature_maps(images, ("value",))
    torch.testing.assert_close(kv["key"], full["key"])
    torch.testing.assert_close(kv["value"], full["value"])
    assert maps["value"].shape == (1, 64, 3, 4)
    torch.testing.assert_close(maps["value"][0, :, 1, 2], full["value"][0, 1 * 4 + 2])


def dinov2_reference_interpolation(pos_embed: torch.Tensor, h0: int, w0: int) -> torch.Tensor:
    """facebookresearch/dinov2 ``interpolate_pos_encoding`` (offset 0.1, no antialias)."""
    n = pos_embed.shape[1] - 1
    m = int(math.sqrt(n))
    patch = pos_embed[:, 1:].reshape(1, m, m, -1).permute(0, 3, 1, 2)
    patch = F.interpolate(
        patch, scale_factor=((h0 + 0.1) / m, (w0 + 0.1) / m), mode="bicubic", antialias=False
    )
    patch = patch.permute(0, 2, 3, 1).reshape(1, h0 * w0, -1)
    return torch.cat((pos_embed[:, :1], patch), dim=1)


def test_position_interpolation_follows_official_dinov2() -> None:
    arch = ViTArch(embed_dim=64, depth=1, num_heads=2, image_size=14 * 37)
    vit = init_random_(VisionTransformer(arch), seed=0)
    with torch.no_grad():
        ours = vit.interpolate_pos_encoding(16, 16)
        ref = dinov2_reference_interpolation(vit.pos_embed, 16, 16)
        size_based = VisionTransformer(
            ViTArch(embed_dim=64, depth=1, num_heads=2, image_size=14 * 37, interpolate_offset=0)
        )
        size_based.load_state_dict(vit.state_dict())
        other = size_based.interpolate_pos_encoding(16, 16)
    assert ours.shape == (1, 257, 64)
    torch.testing.assert_close(ours, ref, atol=0, rtol=0)
    # the 0.1 offset is a real difference (transformers >= 4.4x resizes by size)
    assert not torch.allclose(ours, other, atol=1e-6)
    assert vit.interpolate_pos_encoding(37, 37) is vit.pos_embed


def test_random_init_is_seeded_and_independent_of_global_rng() -> None:
    torch.manual_seed(0)
    a = init_random_(VisionTransformer(TINY), seed=5).state_dict()
    torch.manual_seed(123)
    b = init_random_(VisionTransformer(TINY), seed=5).state_dict()
    c = init_random_(VisionTransformer(TINY), seed=6).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not torch.equal(a["blocks.0.attn.qkv.weight"], c["blocks.0.attn.qkv.weight"])


def test_rejects_image_not_multiple_of_patch() -> None:
    vit = VisionTransformer(TINY)
    with pytest.raises(ValueError, match="multiple of the patch size 14"):
        vit.forward_tokens(torch.zeros(1, 3, 50, 56))
