"""DINOv2 encoders: loading official .pth and Hugging Face safetensors files, errors, freezing."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from gce.errors import UserError
from gce.models.encoders import dinov2
from gce.models.encoders.dinov2 import DINOv2ViTB14, DINOv2ViTS14, build_dinov2
from gce.models.encoders.vit import (
    TOKEN_TYPES,
    VITS14,
    VisionTransformer,
    ViTArch,
    init_random_,
    random_vit,
)
from gce.testing import check_image_encoder

transformers = pytest.importorskip("transformers")

TINY = ViTArch(embed_dim=64, depth=2, num_heads=2)


@pytest.fixture
def tiny_vits14(monkeypatch: pytest.MonkeyPatch) -> ViTArch:
    """Make ``dinov2_vits14`` a 2-block width-64 ViT so file tests stay fast."""
    monkeypatch.setitem(dinov2.DINOV2_ARCHS, "vits14", TINY)
    monkeypatch.delenv(dinov2.WEIGHTS_ENV, raising=False)
    return TINY


def tiny_config(**kw: object) -> DINOv2ViTS14.Config:
    return DINOv2ViTS14.Config(pretrain_image_size=56, **kw)  # type: ignore[arg-type]


def official_checkpoint(path: Path, seed: int = 0, table_side: int = 56) -> dict:
    """A random checkpoint in the official format (with the pretraining-only mask_token)."""
    arch = ViTArch(embed_dim=64, depth=2, num_heads=2, image_size=table_side)
    state = init_random_(VisionTransformer(arch), seed).state_dict()
    gen = torch.Generator().manual_seed(seed + 100)
    state = {k: v + 0.05 * torch.randn(v.shape, generator=gen) for k, v in state.items()}
    torch.save({**state, "mask_token": torch.zeros(1, 64)}, path)
    return state


def random_hf_model(hidden: int, depth: int, heads: int, image_size: int) -> torch.nn.Module:
    config = transformers.Dinov2Config(
        hidden_size=hidden,
        num_hidden_layers=depth,
        num_attention_heads=heads,
        patch_size=14,
        image_size=image_size,
        attn_implementation="eager",
    )
    model = transformers.Dinov2Model(config).eval()
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for name, p in model.named_parameters():
            noise = torch.randn(p.shape, generator=gen)
            base = 1.0 if ("norm" in name and name.endswith("weight")) or "lambda1" in name else 0
            p.copy_(base + 0.1 * noise)
    return model


def hf_outputs(model: torch.nn.Module, images: torch.Tensor) -> dict[str, torch.Tensor]:
    got: dict[str, torch.Tensor] = {}
    last = model.encoder.layer[-1]
    hooks = [
        last.register_forward_hook(lambda m, i, o: got.__setitem__("prenorm", o)),
        last.attention.k_proj.register_forward_hook(lambda m, i, o: got.__setitem__("key", o)),
        last.attention.v_proj.register_forward_hook(lambda m, i, o: got.__setitem__("value", o)),
    ]
    with torch.no_grad():
        got["normed"] = model(pixel_values=images).last_hidden_state
    for h in hooks:
        h.remove()
    return {k: v[:, 1:] for k, v in got.items()}


def legacy_hf_names(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """transformers-5 names -> the spelling in the published facebook/dinov2-* files."""
    out = {}
    for key, value in state.items():
        for new, old in (
            ("attention.q_proj", "attention.attention.query"),
            ("attention.k_proj", "attention.attention.key"),
            ("attention.v_proj", "attention.attention.value"),
            ("attention.o_proj", "attention.output.dense"),
        ):
            key = key.replace(new, old)
        out[key] = value
    return out


def assert_tokens_equal(encoder: torch.nn.Module, ref: dict, images: torch.Tensor) -> None:
    grid = (images.shape[2] // 14, images.shape[3] // 14)
    with torch.no_grad():
        maps = encoder.encode(images, TOKEN_TYPES)
    for name in TOKEN_TYPES:
        tokens = maps[name].flatten(2).transpose(1, 2)
        assert maps[name].shape[-2:] == grid
        torch.testing.assert_close(tokens, ref[name], atol=1e-5, rtol=1e-5, msg=name)


def test_loads_official_checkpoint(tiny_vits14: ViTArch, tmp_path: Path) -> None:
    path = tmp_path / "dinov2_vits14_pretrain.pth"
    state = official_checkpoint(path)
    enc = DINOv2ViTS14(tiny_config(weights=str(path)))
    assert enc.pretrained and enc.weights_path == str(path)
    assert enc.out_dim == 64 and enc.patch_size == 14 and enc.token_types == TOKEN_TYPES
    assert not any(p.requires_grad for p in enc.parameters())
    ref_vit = VisionTransformer(ViTArch(embed_dim=64, depth=2, num_heads=2, image_size=56)).eval()
    ref_vit.load_state_dict(state)
    images = torch.randn(2, 3, 42, 70)
    with torch.no_grad():
        ref, _ = ref_vit.forward_tokens(images, TOKEN_TYPES)
    assert_tokens_equal(enc, ref, images)
    out = enc(images, "value")
    assert out.shape == (2, 64, 3, 5)
    torch.testing.assert_close(enc(images), enc(images, "prenorm"))  # config default


@pytest.mark.parametrize("legacy", [False, True], ids=["transformers5", "published"])
def test_loads_hugging_face_safetensors(tiny_vits14: ViTArch, tmp_path: Path, legacy: bool) -> None:
    hf = random_hf_model(64, 2, 2, image_size=56)
    state = {k: v.contiguous() for k, v in hf.state_dict().items()}
    save_file(legacy_hf_names(state) if legacy else state, str(tmp_path / "model.safetensors"))
    # a folder is searched for model.safetensors; offset 0 matches transformers' resize
    enc = DINOv2ViTS14(tiny_config(weights=str(tmp_path), interpolate_offset=0.0))
    for size in ((56, 56), (42, 70)):
        images = torch.randn(2, 3, *size)
        assert_tokens_equal(enc, hf_outputs(hf, images), images)


def official_to_published_hf(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Official names -> the key names in facebook/dinov2-*'s model.safetensors."""
    out = {
        "embeddings.cls_token": state["cls_token"],
        "embeddings.mask_token": torch.zeros(1, state["cls_token"].shape[-1]),
        "embeddings.position_embeddings": state["pos_embed"],
        "embeddings.patch_embeddings.projection.weight": state["patch_embed.proj.weight"],
        "embeddings.patch_embeddings.projection.bias": state["patch_embed.proj.bias"],
        "layernorm.weight": state["norm.weight"],
        "layernorm.bias": state["norm.bias"],
    }
    depth = 1 + max(int(k.split(".")[1]) for k in state if k.startswith("blocks."))
    for i in range(depth):
        b, h = f"blocks.{i}.", f"encoder.layer.{i}."
        for leaf in ("weight", "bias"):
            q, k, v = state[b + f"attn.qkv.{leaf}"].chunk(3)
            out[h + f"attention.attention.query.{leaf}"] = q.clone()
            out[h + f"attention.attention.key.{leaf}"] = k.clone()
            out[h + f"attention.attention.value.{leaf}"] = v.clone()
            out[h + f"attention.output.dense.{leaf}"] = state[b + f"attn.proj.{leaf}"]
            for part in ("norm1", "norm2", "mlp.fc1", "mlp.fc2"):
                out[h + f"{part}.{leaf}"] = state[b + f"{part}.{leaf}"]
        out[h + "layer_scale1.lambda1"] = state[b + "ls1.gamma"]
        out[h + "layer_scale2.lambda1"] = state[b + "ls2.gamma"]
    return out


def test_real_vits14_size_loads_published_hf_file(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.delenv(dinov2.WEIGHTS_ENV, raising=False)
    source = random_vit(VITS14, seed=0).eval()  # ViT-S/14 as released: 37 x 37 table
    save_file(official_to_published_hf(source.state_dict()), str(tmp_path / "model.safetensors"))
    enc = build_dinov2("vits14", weights=str(tmp_path / "model.safetensors"))
    assert enc.pretrained and enc.out_dim == 384
    assert sum(p.numel() for p in enc.parameters()) == 22_056_576 - 384  # without mask_token
    images = torch.randn(1, 3, 56, 56)
    with torch.no_grad():
        ref, _ = source.forward_tokens(images, ("key",))
        ours = enc(images, "key").flatten(2).transpose(1, 2)
    torch.testing.assert_close(ours, ref["key"], atol=1e-5, rtol=1e-5)


def test_weights_from_environment_variable(tiny_vits14, tmp_path: Path, monkeypatch) -> None:
    official_checkpoint(tmp_path / "dinov2_vits14_pretrain.pth")
    monkeypatch.setenv(dinov2.WEIGHTS_ENV, str(tmp_path))
    enc = DINOv2ViTS14(tiny_config())
    assert enc.pretrained
    assert enc.weights_path == str(tmp_path / "dinov2_vits14_pretrain.pth")


def test_missing_file_says_where_to_get_weights(tiny_vits14, tmp_path: Path) -> None:
    missing = tmp_path / "nowhere.pth"
    with pytest.raises(UserError) as err:
        DINOv2ViTS14(tiny_config(weights=str(missing)))
    text = str(err.value)
    assert str(missing) in text
    assert "dl.fbaipublicfiles.com/dinov2/dinov2_vits14/dinov2_vits14_pretrain.pth" in text
    assert "facebook/dinov2-small" in text and "GCE_DINOV2_WEIGHTS" in text


def test_no_weights_is_an_error_unless_random_init_allowed(tiny_vits14) -> None:
    with pytest.raises(UserError, match="no DINOv2 weights are configured"):
        DINOv2ViTS14(tiny_config())
    enc = DINOv2ViTS14(tiny_config(allow_random_init=True))
    assert enc.pretrained is False and enc.weights_path is None


def test_shape_mismatch_names_the_first_key(tiny_vits14, tmp_path: Path) -> None:
    path = tmp_path / "w.pth"
    official_checkpoint(path, table_side=70)  # a 5 x 5 position table instead of 4 x 4
    with pytest.raises(UserError, match=r"'pos_embed' has shape \(1, 26, 64\).*\(1, 17, 64\)"):
        DINOv2ViTS14(tiny_config(weights=str(path)))


def test_wrong_variant_file_is_named(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setitem(dinov2.DINOV2_ARCHS, "vitb14", TINY)
    monkeypatch.delenv(dinov2.WEIGHTS_ENV, raising=False)
    path = tmp_path / "w.pth"
    state = official_checkpoint(path)
    state = {k: v for k, v in state.items() if k != "norm.bias"}
    torch.save(state, path)
    with pytest.raises(UserError, match=r"lack key 'norm\.bias'"):
        DINOv2ViTB14(DINOv2ViTB14.Config(weights=str(path), pretrain_image_size=56))
    bigger = {k: v for k, v in state.items()}
    bigger["cls_token"] = torch.zeros(1, 1, 384)
    torch.save(bigger, path)
    with pytest.raises(UserError, match="looks like dinov2_vits14"):
        DINOv2ViTB14(DINOv2ViTB14.Config(weights=str(path), pretrain_image_size=56))


def test_unexpected_and_unknown_keys_are_named(tiny_vits14, tmp_path: Path) -> None:
    path = tmp_path / "w.pth"
    state = official_checkpoint(path)
    torch.save({**state, "register_tokens": torch.zeros(1, 4, 64)}, path)
    with pytest.raises(UserError, match=r"unexpected key 'register_tokens'.*Register-token"):
        DINOv2ViTS14(tiny_config(weights=str(path)))
    hf_path = tmp_path / "model.safetensors"
    save_file(
        {
            "embeddings.cls_token": torch.zeros(1, 1, 64),
            "encoder.layer.0.mlp.weights_in.weight": torch.zeros(8, 64),
        },
        str(hf_path),
    )
    with pytest.raises(UserError, match=r"'encoder\.layer\.0\.mlp\.weights_in\.weight' has no"):
        DINOv2ViTS14(tiny_config(weights=str(hf_path)))


def test_unreadable_file_is_a_user_error(tiny_vits14, tmp_path: Path) -> None:
    path = tmp_path / "broken.pth"
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(UserError, match="cannot read DINOv2 weights"):
        DINOv2ViTS14(tiny_config(weights=str(path)))


def test_unknown_token_type_and_bad_size_are_user_errors(tiny_vits14) -> None:
    with pytest.raises(UserError, match=r"no token type 'keys'.*prenorm, normed, key, value"):
        DINOv2ViTS14(tiny_config(allow_random_init=True))(torch.zeros(1, 3, 28, 28), "keys")
    with pytest.raises(UserError, match="not a multiple of the patch size 14"):
        DINOv2ViTS14(tiny_config(allow_random_init=True))(torch.zeros(1, 3, 30, 28))


def test_unfrozen_encoder_trains(tiny_vits14) -> None:
    enc = DINOv2ViTS14(tiny_config(allow_random_init=True, frozen=False))
    enc(torch.randn(1, 3, 28, 28), "normed").square().sum().backward()
    assert all(p.requires_grad and p.grad is not None for p in enc.parameters())


def test_config_round_trip_rebuilds_the_same_network(tiny_vits14, tmp_path: Path) -> None:
    path = tmp_path / "w.pth"
    official_checkpoint(path)
    enc = DINOv2ViTS14(tiny_config(weights=str(path), token_type="value"))
    again = DINOv2ViTS14(enc.config)
    images = torch.randn(1, 3, 28, 28)
    torch.testing.assert_close(enc(images), again(images))
    fresh = DINOv2ViTS14(tiny_config(allow_random_init=True, seed=9))
    fresh.load_state_dict(enc.state_dict())
    torch.testing.assert_close(fresh(images, "value"), enc(images))


@pytest.mark.parametrize("token_type", ["prenorm", "value"])
def test_passes_contract_checks(tiny_vits14, token_type: str) -> None:
    check_image_encoder(DINOv2ViTS14, tiny_config(allow_random_init=True, token_type=token_type))


def test_unfrozen_encoder_passes_contract_checks(tiny_vits14) -> None:
    check_image_encoder(DINOv2ViTS14, tiny_config(allow_random_init=True, frozen=False))


@pytest.mark.parametrize(
    ("cls", "file_name", "hf_id"),
    [
        (DINOv2ViTS14, "dinov2_vits14_pretrain.pth", "facebook/dinov2-small"),
        (DINOv2ViTB14, "dinov2_vitb14_pretrain.pth", "facebook/dinov2-base"),
        (dinov2.DINOv2ViTL14, "dinov2_vitl14_pretrain.pth", "facebook/dinov2-large"),
    ],
)
def test_each_variant_names_its_own_weights(cls, file_name, hf_id, monkeypatch) -> None:
    monkeypatch.delenv(dinov2.WEIGHTS_ENV, raising=False)
    with pytest.raises(UserError) as err:
        cls(cls.Config())
    assert file_name in str(err.value) and hf_id in str(err.value)
