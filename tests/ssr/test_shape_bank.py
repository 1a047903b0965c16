"""The shape bank: prototypes, stage-2 reconstructions and semantics as the priors read them."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from gce.errors import DataError, UserError
from gce.models.priors import InstanceGeometryPrior, InstanceSemanticPrior, PriorConfig
from gce.pipeline.store import Artifact
from gce.ssr.prototypes import SemanticPrototypes, save_prototypes
from gce.ssr.shape_bank import ShapeBank, load_shape_bank
from gce.ssr.stage1_artifact import save_stage1_artifact
from gce.ssr.stage2_artifact import (
    Stage2Artifact,
    build_regressor,
    load_stage2_artifact,
    save_stage2_artifact,
)
from helpers.synthetic_shapes import TINY_ENCODER, partial_clouds, synthetic_stage1, tiny_regressor


def _trained_like(regressor: torch.nn.Module) -> torch.nn.Module:
    torch.manual_seed(3)
    with torch.no_grad():
        for parameter in regressor.parameters():
            parameter.normal_(0, 0.2)
    return regressor.eval()


def _inputs(
    tmp_path: Path, semantic_dim: int = 0, token_type: str = "key"
) -> tuple[dict[str, Artifact], torch.nn.Module]:
    stage1 = synthetic_stage1()
    save_stage1_artifact(tmp_path / "s1", stage1)
    regressor = _trained_like(
        build_regressor(TINY_ENCODER, 3, stage1.num_basis, (16,), "exp", False)
    )
    save_stage2_artifact(
        tmp_path / "s2", Stage2Artifact(regressor, stage1.category_names, TINY_ENCODER)
    )
    inputs = {
        "shape_stage1": Artifact("shape_stage1", "a", tmp_path / "s1"),
        "shape_stage2": Artifact("shape_stage2", "b", tmp_path / "s2"),
    }
    if semantic_dim:
        prototypes = SemanticPrototypes(
            category_names=stage1.category_names,
            c_sem=torch.randn(3, stage1.num_points, semantic_dim),
            trained=torch.tensor([True, True, False]),
            points=stage1.prototypes,
            instance_counts=[2, 2, 0],
            encoder="vit_demo",
            token_type=token_type,
            pretrained=False,
        )
        save_prototypes(tmp_path / "p", prototypes)
        inputs["prototypes"] = Artifact("prototypes", "c", tmp_path / "p")
    return inputs, regressor


def test_mean_shape_is_the_prototype_and_an_untrained_regressor_reconstructs_it() -> None:
    stage1 = synthetic_stage1()
    bank = ShapeBank.from_artifacts(stage1, tiny_regressor(stage1))
    category = torch.tensor([0, 1, 1])
    assert torch.equal(bank.mean_shape(category), stage1.prototypes[category])
    reconstruction = bank.reconstruct(partial_clouds(3), category)
    assert torch.allclose(reconstruction, stage1.prototypes[category])  # a = 0, s = 1
    assert bank.num_points == stage1.num_points and bank.semantic_dim == 0
    assert bank.semantic(category).shape == (3, stage1.num_points, 0)


def test_decode_is_the_stage1_model() -> None:
    stage1 = synthetic_stage1()
    bank = ShapeBank.from_artifacts(stage1)
    category, codes, scale = stage1.code_table()[:3]
    assert torch.allclose(
        bank.decode(category, codes, scale), stage1.reconstruct_instances(), atol=1e-6
    )


def test_artifacts_round_trip_into_the_bank_with_semantics(tmp_path: Path) -> None:
    inputs, regressor = _inputs(tmp_path, semantic_dim=6)
    bank = load_shape_bank(inputs, "key")
    assert bank.semantic_dim == 6 and bank.semantic(torch.tensor([1])).shape == (1, 32, 6)
    observed, category = partial_clouds(2), torch.tensor([0, 1])
    codes, scale = regressor(observed, category)
    expected = bank.decode(category, codes, scale)
    assert torch.allclose(bank.reconstruct(observed, category), expected, atol=1e-5)
    assert not torch.allclose(expected, bank.mean_shape(category))
    header = json.loads((tmp_path / "s2" / "regressor.json").read_text())
    assert header["format"] == "gce.shape_stage2" and header["version"] == 1
    # no token type (a prior without semantics): no prototypes needed
    assert load_shape_bank(inputs, None).semantic_dim == 0


def test_semantic_reconstruct_centres_its_input_and_returns_points_and_features(
    tmp_path: Path,
) -> None:
    inputs, _ = _inputs(tmp_path, semantic_dim=4, token_type="value")
    bank = load_shape_bank(inputs, "value")
    cloud = partial_clouds(1)[0]
    points, features = bank.semantic_reconstruct(cloud + torch.tensor([0.1, -0.2, 0.7]), 1)
    assert points.shape == (32, 3) and features.shape == (32, 4)
    assert torch.allclose(points, bank.reconstruct(cloud[None], torch.tensor([1]))[0], atol=1e-5)
    assert torch.equal(features, bank.semantics[1])
    batched, _ = bank.semantic_reconstruct(partial_clouds(2), torch.tensor([0, 1]))
    assert batched.shape == (2, 32, 3)


def test_bank_is_a_module_with_buffers_and_serves_the_priors(tmp_path: Path) -> None:
    inputs, _ = _inputs(tmp_path, semantic_dim=5)
    bank = load_shape_bank(inputs, "key")
    assert {"prototypes", "basis", "semantics"} <= {n for n, _ in bank.named_buffers()}
    bank.double()
    assert bank.prototypes.dtype == torch.float64
    bank.float().train()
    assert not bank.regressor.training  # the frozen regressor stays in eval mode
    prior = InstanceSemanticPrior(PriorConfig(semantic_dim=5))
    prior.bind(bank)
    out = prior(partial_clouds(2), torch.tensor([0, 1]))
    assert out.xyz.shape == (2, 32, 3) and out.semantic.shape == (2, 32, 5)
    geometry = InstanceGeometryPrior(PriorConfig())
    geometry.bind(load_shape_bank({k: v for k, v in inputs.items() if k != "prototypes"}, "key"))
    assert geometry(partial_clouds(2), torch.tensor([0, 1])).semantic is None


def test_errors_are_clear(tmp_path: Path) -> None:
    inputs, _ = _inputs(tmp_path, semantic_dim=3)
    with pytest.raises(DataError, match="'key' tokens but the fusion reads 'value'"):
        load_shape_bank(inputs, "value")
    bank = load_shape_bank(inputs, None)
    with pytest.raises(DataError, match="no stage-1 shape model"):
        bank.mean_shape(torch.tensor([2]))  # the synthetic artifact's last class is untrained
    no_stage2 = load_shape_bank({"shape_stage1": inputs["shape_stage1"]}, None)
    with pytest.raises(UserError, match="shape_stage2"):
        no_stage2.reconstruct(partial_clouds(1), torch.tensor([0]))
    with pytest.raises(UserError, match="shape_stage1"):
        load_shape_bank({}, None)
    header = tmp_path / "s2" / "regressor.json"
    data = json.loads(header.read_text())
    header.write_text(json.dumps({**data, "version": 99}))
    with pytest.raises(UserError, match="version 99"):
        load_stage2_artifact(tmp_path / "s2")
    (tmp_path / "s2" / "regressor.safetensors").unlink()
    with pytest.raises(DataError, match="missing"):
        load_stage2_artifact(tmp_path / "s2")
    with pytest.raises(DataError, match="c_sem must be"):
        ShapeBank(torch.zeros(2, 8, 3), torch.zeros(2, 1, 8, 3), semantics=torch.zeros(2, 7, 4))


def test_semantic_prototypes_of_another_stage1_artifact_are_refused(tmp_path: Path) -> None:
    inputs, _ = _inputs(tmp_path, semantic_dim=3)
    stage1 = synthetic_stage1(seed=5)  # other prototype points, same shapes
    save_stage1_artifact(tmp_path / "other", stage1)
    inputs["shape_stage1"] = Artifact("shape_stage1", "z", tmp_path / "other")
    with pytest.raises(DataError, match="other stage-1 prototype points"):
        load_shape_bank(inputs, "key")


def test_bank_state_is_weights_only_data_that_rebuilds_the_same_bank(tmp_path: Path) -> None:
    from gce.ssr.shape_bank import bank_from_state, bank_state

    inputs, _ = _inputs(tmp_path, semantic_dim=4, token_type="key")
    path = tmp_path / "bank.pt"
    torch.save(bank_state(inputs), path)
    state = torch.load(path, weights_only=True)  # plain data only: the model file stays safe
    rebuilt, original = bank_from_state(state, "key"), load_shape_bank(inputs, "key")
    category = torch.tensor([0, 1])
    clouds = partial_clouds(2)
    assert torch.equal(
        rebuilt.reconstruct(clouds, category), original.reconstruct(clouds, category)
    )
    assert torch.equal(rebuilt.semantic(category), original.semantic(category))
    assert rebuilt.trained == original.trained and rebuilt.frame == original.frame
    assert rebuilt.category_names == original.category_names
    assert bank_from_state(state, None).semantic_dim == 0  # a fusion that reads no semantics
    with pytest.raises(DataError, match="'key' tokens but the fusion reads 'value'"):
        bank_from_state(state, "value")
    with pytest.raises(UserError, match="version 7"):
        bank_from_state({**state, "version": 7}, "key")
    geometry_only = bank_state({k: v for k, v in inputs.items() if k != "prototypes"})
    assert geometry_only["semantics"] is None
    assert bank_from_state(geometry_only, "key").semantic_dim == 0
