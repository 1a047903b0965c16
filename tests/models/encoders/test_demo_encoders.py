"""Demo encoders: vit_demo (random frozen ViT) and synthcat_parts (part-id oracle)."""

from __future__ import annotations

from importlib.metadata import EntryPoint

import pytest
import torch

from gce import registry
from gce.errors import UserError
from gce.models.encoders.demo import RandomViTDemo, SynthCatPartsOracle
from gce.models.encoders.vit import TOKEN_TYPES
from gce.testing import check_image_encoder

ENTRY_POINTS = {  # what pyproject.toml declares for these encoders (group gce.encoders)
    "dinov2_vits14": "gce.config.components.encoders:DINOV2_VITS14",
    "dinov2_vitb14": "gce.config.components.encoders:DINOV2_VITB14",
    "dinov2_vitl14": "gce.config.components.encoders:DINOV2_VITL14",
    "vit_demo": "gce.config.components.encoders:VIT_DEMO",
    "synthcat_parts": "gce.config.components.encoders:SYNTHCAT_PARTS",
}
CLASSES = {
    "dinov2_vits14": "gce.models.encoders.dinov2:DINOv2ViTS14",
    "dinov2_vitb14": "gce.models.encoders.dinov2:DINOv2ViTB14",
    "dinov2_vitl14": "gce.models.encoders.dinov2:DINOv2ViTL14",
    "vit_demo": "gce.models.encoders.demo:RandomViTDemo",
    "synthcat_parts": "gce.models.encoders.demo:SynthCatPartsOracle",
}
SMALL_VIT = RandomViTDemo.Config(embed_dim=32, depth=2, num_heads=2, image_size=56)


@pytest.fixture
def declared_registry(monkeypatch: pytest.MonkeyPatch) -> registry.Registry:
    entries = [(EntryPoint(n, t, "gce.encoders"), "gce", "0.1.0") for n, t in ENTRY_POINTS.items()]
    reg = registry.Registry(entries=entries, autoload=True)
    monkeypatch.setattr(registry, "get_registry", lambda enabled=(): reg)
    return reg


def test_vit_demo_passes_contract(declared_registry) -> None:
    check_image_encoder(RandomViTDemo, SMALL_VIT, name="vit_demo")


def test_synthcat_parts_passes_contract(declared_registry) -> None:
    check_image_encoder(SynthCatPartsOracle, SynthCatPartsOracle.Config(), name="synthcat_parts")


def test_declared_entry_points_resolve_to_the_encoder_classes(declared_registry) -> None:
    for name, target in CLASSES.items():
        cls = declared_registry.get("gce.encoders", name)
        assert f"{cls.__module__}:{cls.__qualname__}" == target


def test_demo_encoders_say_they_are_not_pretrained() -> None:
    for cls, config in ((RandomViTDemo, SMALL_VIT), (SynthCatPartsOracle, None)):
        enc = cls(config or cls.Config())
        assert enc.pretrained is False
        assert cls.__doc__.startswith("NOT PRETRAINED")
    assert not any(p.requires_grad for p in RandomViTDemo(SMALL_VIT).parameters())


def test_vit_demo_default_size_and_seeded_weights() -> None:
    enc = RandomViTDemo(RandomViTDemo.Config())
    assert enc.token_types == TOKEN_TYPES and enc.out_dim == 96 and enc.patch_size == 14
    assert sum(p.numel() for p in enc.parameters()) < 1_000_000  # demo-sized (ViT-S: 22 M)
    images = torch.randn(1, 3, 28, 28)
    same = RandomViTDemo(RandomViTDemo.Config())
    other = RandomViTDemo(RandomViTDemo.Config(seed=1))
    with torch.no_grad():
        torch.testing.assert_close(enc(images, "key"), same(images, "key"))
        assert not torch.allclose(enc(images, "key"), other(images, "key"))
        assert not torch.allclose(enc(images, "key"), enc(images, "value"))
    with pytest.raises(UserError, match="no token type 'cls'"):
        enc(images, "cls")


def oracle(**kw) -> SynthCatPartsOracle:
    return SynthCatPartsOracle(SynthCatPartsOracle.Config(num_parts=6, dim=8, patch_size=2, **kw))


def test_oracle_tokens_are_mean_part_embeddings() -> None:
    enc = oracle()
    ids = torch.zeros(1, 1, 2, 4, dtype=torch.long)
    ids[0, 0, :, :2] = 3  # left patch: all part 3
    ids[0, 0, 0, 2:] = 5  # right patch: half part 5, half background
    out = enc(ids, "prenorm")
    assert out.shape == (1, 8, 1, 2)
    torch.testing.assert_close(out[0, :, 0, 0], enc.table[3])
    torch.testing.assert_close(out[0, :, 0, 1], (enc.table[5] + enc.table[0]) / 2)
    torch.testing.assert_close(enc(ids.float(), "prenorm"), out)  # float ids accepted
    # distinct parts (background included) get orthogonal embeddings of norm sqrt(dim)
    gram = enc.table @ enc.table.T
    torch.testing.assert_close(gram, 8.0 * torch.eye(6), atol=1e-5, rtol=0)


def test_oracle_key_and_value_are_distinct_isometric_maps_of_normed() -> None:
    enc = oracle(token_type="value")
    ids = torch.randint(0, 6, (2, 1, 8, 8))
    maps = enc.encode(ids, TOKEN_TYPES)
    normed = maps["normed"].flatten(2)
    for name in ("key", "value"):
        torch.testing.assert_close(maps[name].flatten(2).norm(dim=1), normed.norm(dim=1))
    assert not torch.allclose(maps["key"], maps["value"], atol=1e-3)
    torch.testing.assert_close(enc(ids), maps["value"])  # config default token type
    # the key -> value relation is one fixed linear map, as in a ViT's last attention layer
    relation = enc.value_map @ enc.key_map.T
    torch.testing.assert_close(
        torch.einsum("ij,bjn->bin", relation, maps["key"].flatten(2)), maps["value"].flatten(2)
    )


def test_oracle_rejects_bad_part_maps() -> None:
    enc = oracle()
    with pytest.raises(UserError, match="non-integer values"):
        enc(torch.full((1, 1, 4, 4), 1.5))
    with pytest.raises(UserError, match=r"outside \[0, 6\).*num_parts"):
        enc(torch.full((1, 1, 4, 4), 6))
    with pytest.raises(UserError, match=r"\(B, 1, H, W\) from batch key 'parts'"):
        enc(torch.zeros(1, 3, 4, 4))
    with pytest.raises(UserError, match="not a multiple of the patch size 2"):
        enc(torch.zeros(1, 1, 5, 4))
    with pytest.raises(UserError, match="no token type 'keys'"):
        enc(torch.zeros(1, 1, 4, 4), "keys")
    assert enc.input_key == "parts" and enc.in_channels == 1
