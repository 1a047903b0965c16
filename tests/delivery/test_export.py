"""``gce export``: one weights-only model file that rebuilds the trained network exactly."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from gce.cli import main
from gce.commands import export as export_command
from gce.delivery.export import EXTRA_STATE_PROVIDERS, export_model, read_export, resolve_source
from gce.delivery.predict import load_model
from gce.errors import UserError
from helpers.tiny_recipes import TINY_POSE


@dataclasses.dataclass
class Trained:
    """A tiny pose run and its export."""

    recipe: Path
    artifact: Path
    run_dir: Path
    model: Path


def train_and_export(tmp_path_factory: pytest.TempPathFactory, synthcat_root: Path) -> Trained:
    """Fit the tiny pose recipe (1 epoch) once per session and export it.

    Shared by the export, predict and overlay tests through a fixed folder of the session's
    temporary root, so the recipe trains once however many modules ask.
    """
    base = tmp_path_factory.getbasetemp() / "gce_export_run"
    recipe = base / "tiny_pose.yaml"
    model = base / "model.pt"
    if not model.is_file():
        base.mkdir(parents=True, exist_ok=True)
        text = TINY_POSE.format(runs=base / "runs", root=synthcat_root)
        recipe.write_text(text.replace("epochs: 2", "epochs: 1"))
        assert main(["fit", str(recipe)]) == 0
        (artifact,) = [p for p in (base / "runs/artifacts/pose").iterdir() if p.is_dir()]
        assert main(["export", str(artifact), "--out", str(model)]) == 0
    (artifact,) = [p for p in (base / "runs/artifacts/pose").iterdir() if p.is_dir()]
    (run_dir,) = [p for p in (base / "runs/tiny_pose/pose").iterdir() if p.is_dir()]
    return Trained(recipe, artifact, run_dir, model)


@pytest.fixture(scope="session")
def trained(tmp_path_factory: pytest.TempPathFactory, synthcat_root: Path) -> Trained:
    return train_and_export(tmp_path_factory, synthcat_root)


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    export_command.add_arguments(parser)
    return parser.parse_args(argv)


def test_model_file_is_weights_only_versioned_and_self_describing(trained: Trained) -> None:
    content = torch.load(trained.model, weights_only=True)
    assert content["format"] == "gce-model" and content["version"] == 1
    recorded = yaml.safe_load((trained.run_dir / "recipe.yaml").read_text())
    assert yaml.safe_load(content["recipe"]) == recorded
    assert "pose.prior: gce.priors/none from built-in 0.1.0" in content["plugin_versions"]
    assert content["categories"][:4] == ["box", "bottle", "can", "cup"]
    assert content["protocol"] == "housecat6d"
    assert content["sample"]["num_points"] == 128 and content["sample"]["image_size"] == 56
    assert content["extra_state"] == {}  # prior none: no shape bank
    # the demo encoder is tiny and seeded: its weights are embedded
    assert content["image_encoder"]["embedded"] is True
    assert any(k.startswith("image_encoder.") for k in content["network"])
    trained_state = torch.load(trained.artifact / "network.pt", weights_only=True)
    assert content["network"].keys() == trained_state.keys()
    assert all(torch.equal(content["network"][k], v) for k, v in trained_state.items())


def test_loaded_model_computes_what_the_trained_network_computes(trained: Trained) -> None:
    model = load_model(trained.model)
    reference = resolve_source(trained.artifact).network.eval()
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    depth = np.full((120, 160), 600, np.uint16)
    mask = np.zeros((120, 160), bool)
    mask[40:80, 50:100] = True
    K = np.array([[200.0, 0.0, 80.0], [0.0, 200.0, 60.0], [0.0, 0.0, 1.0]])
    samples, _, _ = model.samples(rgb, depth, K, [mask], ["cup"])
    got = model.forward_samples(samples)
    reference_model = dataclasses.replace(model, network=reference)
    want = reference_model.forward_samples(samples)
    for key in ("rotation", "translation", "size", "keypoints"):
        torch.testing.assert_close(got[key], want[key], rtol=0, atol=0)


def test_lightning_checkpoint_exports_with_its_recipe(trained: Trained, tmp_path: Path) -> None:
    out = tmp_path / "from_ckpt.pt"
    args = _parse(
        [
            str(trained.artifact / "last.ckpt"),
            "--out",
            str(out),
            "--recipe",
            str(trained.run_dir / "recipe.yaml"),
        ]
    )
    assert export_command.run(args) == 0
    from_ckpt, from_artifact = read_export(out), read_export(trained.model)
    assert from_ckpt["source"]["kind"] == "checkpoint"
    assert from_ckpt["network"].keys() == from_artifact["network"].keys()
    for key, value in from_artifact["network"].items():
        assert torch.equal(from_ckpt["network"][key], value), key


def test_checkpoint_without_recipe_says_to_pass_one(trained: Trained, tmp_path: Path) -> None:
    with pytest.raises(UserError, match="--recipe"):
        export_command.run(
            _parse([str(trained.artifact / "last.ckpt"), "--out", str(tmp_path / "m.pt")])
        )


def test_unknown_version_and_foreign_files_are_refused(trained: Trained, tmp_path: Path) -> None:
    content = torch.load(trained.model, weights_only=True)
    content["version"] = 2
    newer = tmp_path / "newer.pt"
    torch.save(content, newer)
    with pytest.raises(UserError, match=r"version 2.*version 1"):
        load_model(newer)
    with pytest.raises(UserError, match="not a gce model file"):
        load_model(trained.artifact / "last.ckpt")
    with pytest.raises(UserError, match="no such model file"):
        load_model(tmp_path / "missing.pt")


class _FakeBank:
    """An extra-state provider standing in for the shape stages' bank."""

    def __init__(self) -> None:
        self.restored: dict[str, torch.Tensor] | None = None

    def collect(self, source: object) -> dict[str, torch.Tensor]:
        return {"codes": torch.arange(6.0).reshape(2, 3)}

    def restore(self, network: object, state: dict[str, torch.Tensor], path: Path) -> None:
        self.restored = state


def test_extra_state_round_trips_through_its_provider(
    trained: Trained, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    provider = _FakeBank()
    monkeypatch.setitem(EXTRA_STATE_PROVIDERS, "fake_bank", provider)
    out = export_model(trained.artifact, tmp_path / "with_bank.pt")
    assert torch.equal(
        torch.load(out, weights_only=True)["extra_state"]["fake_bank"]["codes"],
        torch.arange(6.0).reshape(2, 3),
    )
    load_model(out)
    assert provider.restored is not None and provider.restored["codes"].shape == (2, 3)
    monkeypatch.delitem(EXTRA_STATE_PROVIDERS, "fake_bank")
    with pytest.raises(UserError, match="extra state 'fake_bank'"):
        load_model(out)


def test_dinov2_weights_are_referenced_by_name_and_sha256(trained: Trained, tmp_path: Path) -> None:
    from gce.config.recipe import load_recipe
    from gce.delivery.export import build_from_recipe
    from gce.models.encoders.dinov2 import build_dinov2

    weights = tmp_path / "dinov2_vits14_pretrain.pth"
    encoder = build_dinov2("vits14", allow_random_init=True, seed=3)
    torch.save(encoder.vit.state_dict(), weights)
    recipe = yaml.safe_load((trained.run_dir / "recipe.yaml").read_text())
    recipe["pose"]["image_encoder"] = {"name": "dinov2_vits14", "weights": str(weights)}
    recipe_path = tmp_path / "dino.yaml"
    recipe_path.write_text(yaml.safe_dump(recipe))
    network, _, _ = build_from_recipe(load_recipe(recipe_path))
    checkpoint = tmp_path / "network.pt"
    torch.save(network.state_dict(), checkpoint)
    out = export_model(checkpoint, tmp_path / "dino_model.pt", recipe=recipe_path)
    content = read_export(out)
    assert content["image_encoder"]["embedded"] is False
    assert content["image_encoder"]["weights_file"] == weights.name
    assert not any(k.startswith("image_encoder.") for k in content["network"])
    assert out.stat().st_size < weights.stat().st_size / 4
    moved = tmp_path / "elsewhere.pth"
    weights.rename(moved)
    with pytest.raises(UserError, match=r"dinov2_vits14_pretrain\.pth .*not embedded"):
        load_model(out)
    model = load_model(out, dinov2_weights=moved)
    for key, value in network.state_dict().items():
        assert torch.equal(model.network.state_dict()[key], value), key
    torch.save(build_dinov2("vits14", allow_random_init=True, seed=4).vit.state_dict(), moved)
    with pytest.raises(UserError, match="sha256"):
        load_model(out, dinov2_weights=moved)


RECIPES = Path(__file__).parents[2] / "recipes"
DEMO_VIT = (
    "pose.image_encoder={name: vit_demo, embed_dim: 24, depth: 1, num_heads: 2, image_size: 56}"
)


@pytest.fixture(scope="module")
def full_model(tmp_path_factory: pytest.TempPathFactory, synthcat_root: Path) -> tuple[Path, Path]:
    """The paper's full model (prior ``instance_semantic``, all four stages) at tiny size.

    ``synthcat.yaml`` with the tiny preset and an RGB demo ViT (its part oracle reads SynthCat's
    part maps, which ``predict`` has not): the pose artifact and its export.
    """
    base = tmp_path_factory.mktemp("full_export")
    argv = [
        "fit",
        str(RECIPES / "synthcat.yaml"),
        str(RECIPES / "tiny.yaml"),
        f"paths.runs={base / 'runs'}",
        f"data.root={synthcat_root}",
        "data.generate=null",
        "~pose.image_encoder",
        DEMO_VIT,
        "pose.prior.semantic_dim=24",
    ]
    assert main(argv) == 0
    (artifact,) = [p for p in (base / "runs/artifacts/pose").iterdir() if p.is_dir()]
    model = base / "model.pt"
    assert main(["export", str(artifact), "--out", str(model)]) == 0
    return artifact, model


def test_full_model_exports_its_shape_bank_and_predicts_as_trained(full_model) -> None:
    from gce.ssr.shape_bank import load_shape_bank

    artifact, path = full_model
    content = read_export(path)
    bank = content["extra_state"]["shape_bank"]
    assert bank["regressor"] is not None and bank["semantic_token_type"] == "key"
    assert tuple(bank["semantics"].shape)[::2] == (10, 24)  # c_sem (K, I, C)
    model = load_model(path)
    source = resolve_source(artifact)
    reference = source.network
    tokens = reference.fusion.prototype_tokens
    reference.prior.bind(load_shape_bank(source.inputs, tokens, source.loaded.registry))
    reference_model = dataclasses.replace(model, network=reference.eval())
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    depth = np.full((120, 160), 600, np.uint16)
    mask = np.zeros((120, 160), bool)
    mask[40:80, 50:100] = True
    K = np.array([[200.0, 0.0, 80.0], [0.0, 200.0, 60.0], [0.0, 0.0, 1.0]])
    samples, _, _ = model.samples(rgb, depth, K, [mask], ["cup"])
    got, want = model.forward_samples(samples), reference_model.forward_samples(samples)
    for key in ("rotation", "translation", "size", "keypoints"):
        torch.testing.assert_close(got[key], want[key], rtol=0, atol=0)
    (prediction,) = model.predict(rgb, depth, K, [mask], ["cup"])
    assert prediction["category"] == "cup" and np.isfinite(prediction["R"]).all()
