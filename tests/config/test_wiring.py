"""Widths that components exchange: filled in when null, else a mismatch is exit 2 naming keys."""

from __future__ import annotations

import pytest

from gce.cli import main
from gce.config.recipe import load_recipe
from gce.config.wiring import wire_pose

RECIPE = "recipes/synthcat.yaml"  # C = 128, C2 = 64, point out_dim 64, Cs = 64, npoints[0] 128


def config_error(capsys: pytest.CaptureFixture[str], *overrides: str) -> str:
    assert main(["config", RECIPE, *overrides]) == 2
    return capsys.readouterr().err


def test_point_encoder_width_names_both_sides_and_their_keys(
    capsys: pytest.CaptureFixture[str],
) -> None:
    err = config_error(capsys, "pose.network.image_feature_dim=32")
    assert "point encoder 'pointnet2_msg' (built-in) has out_dim=64" in err
    assert "set by pose.point_encoder.fp_mlps" in err
    assert "feature_dim - image_feature_dim=96" in err
    assert "pose.network.feature_dim, pose.network.image_feature_dim" in err
    assert "Traceback" not in err


def test_fusion_width_must_equal_the_network_width(capsys: pytest.CaptureFixture[str]) -> None:
    err = config_error(capsys, "pose.fusion.feature_dim=96")
    assert "fusion 'gce_key' (built-in) has feature_dim=96 (set by pose.fusion.feature_dim)" in err
    assert "the network has feature_dim=128 (set by pose.network.feature_dim)" in err


def test_fusion_semantic_width_must_equal_the_prior(capsys: pytest.CaptureFixture[str]) -> None:
    err = config_error(capsys, "pose.fusion.semantic_dim=32")
    assert "global_feature_dim=32 (set by pose.fusion.semantic_dim)" in err
    assert "prior 'instance_semantic' (built-in) has semantic_dim=64" in err
    assert "(set by pose.prior.semantic_dim)" in err


def test_prior_semantic_width_must_equal_the_prototype_encoder(
    capsys: pytest.CaptureFixture[str],
) -> None:
    err = config_error(capsys, "pose.prior.semantic_dim=32")
    assert "prior 'instance_semantic' (built-in) has semantic_dim=32" in err
    assert "image encoder 'synthcat_parts' (built-in) has out_dim=64" in err
    assert "pose.image_encoder.dim" in err


def test_too_few_points_for_the_first_sampling_level(capsys: pytest.CaptureFixture[str]) -> None:
    err = config_error(capsys, "data.num_points=100")
    assert "data.num_points=100" in err
    assert "min_points=128 (set by pose.point_encoder.npoints)" in err


def test_a_consistent_recipe_validates_and_null_widths_are_filled() -> None:
    loaded = load_recipe(RECIPE)
    pose = loaded.recipe.pose
    assert pose.fusion.config.semantic_dim is None  # the recipe leaves it to the prior
    wiring = wire_pose(pose, loaded.recipe.data, loaded.registry)
    assert wiring.problems == []
    assert wiring.fusion.semantic_dim == 64 and wiring.fusion.use_geometry is True


def test_example_plugin_fills_its_widths_and_reports_a_wrong_one(
    capsys: pytest.CaptureFixture[str],
) -> None:
    pytest.importorskip("gce_plugin_example")
    replace = ["~pose.fusion", "pose.fusion={name: gated_pool}"]
    loaded = load_recipe(RECIPE, replace)
    wiring = wire_pose(loaded.recipe.pose, loaded.recipe.data, loaded.registry)
    assert (wiring.fusion.feature_dim, wiring.fusion.global_feature_dim) == (128, 64)
    err = config_error(
        capsys, "~pose.fusion", "pose.fusion={name: gated_pool, global_feature_dim: 0}"
    )
    assert "fusion 'gated_pool' (from gce-plugin-example 0.2.0)" in err
    assert "global_feature_dim=0 (set by pose.fusion.global_feature_dim)" in err
    assert "semantic_dim=64 (set by pose.prior.semantic_dim)" in err
