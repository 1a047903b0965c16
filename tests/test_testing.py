"""gce.testing catches components that break their contract."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from torch import Tensor, nn

from gce.models.interfaces import Fusion, PointEncoder
from gce.testing import ContractError, check_component, check_fusion
from helpers.fake_plugins import FakeFusion, FakePointEncoder, FakePrior


def test_well_behaved_components_pass() -> None:
    check_fusion(FakeFusion, FakeFusion.Config(feature_dim=8, widths=(2, 3)))
    check_component(FakePointEncoder)
    check_component(FakePrior)


class WrongShape(PointEncoder):
    """Drops the point axis."""

    @dataclasses.dataclass
    class Config:
        out_dim: int = 4

    def __init__(self, config: Config) -> None:
        super().__init__(config)
        self.out_dim = config.out_dim
        self.linear = nn.Linear(3, config.out_dim)

    def forward(self, xyz: Tensor, features: Tensor | None = None) -> Tensor:
        return self.linear(xyz).mean(dim=1)


class Unstable(Fusion):
    """Random output: breaks the state-dict round trip."""

    @dataclasses.dataclass
    class Config:
        feature_dim: int = 4

    def __init__(self, config: Config) -> None:
        super().__init__(config)
        self.feature_dim = config.feature_dim
        self.scale = nn.Parameter(torch.ones(1))

    def forward(self, keypoint_xyz, keypoint_features, global_xyz, global_features):
        return keypoint_features * self.scale + torch.randn_like(keypoint_features)


class LosesConfig(Fusion):
    """Stores a tuple config field that does not survive a YAML round trip."""

    @dataclasses.dataclass
    class Config:
        feature_dim: int = 4
        table: dict = dataclasses.field(default_factory=lambda: {"k": object()})

    def __init__(self, config: Config) -> None:
        super().__init__(config)
        self.feature_dim = config.feature_dim

    def forward(self, keypoint_xyz, keypoint_features, global_xyz, global_features):
        return keypoint_features


def test_wrong_shape_is_caught() -> None:
    with pytest.raises(ContractError, match="point encoder output must be"):
        check_component(WrongShape)


def test_nondeterminism_is_caught() -> None:
    with pytest.raises(ContractError, match="differ"):
        check_component(Unstable)


def test_unserialisable_config_is_caught() -> None:
    with pytest.raises(Exception):  # noqa: B017 - yaml refuses the object
        check_component(LosesConfig)


def test_registered_name_must_resolve_to_the_class() -> None:
    pytest.importorskip("gce_plugin_example")
    with pytest.raises(ContractError, match="resolves to"):
        check_fusion(FakeFusion, name="gated_pool")


class Undeclared(PointEncoder):
    """A well-behaved encoder that states no plugin API."""

    @dataclasses.dataclass
    class Config:
        out_dim: int = 4

    def __init__(self, config: Config) -> None:
        super().__init__(config)
        self.out_dim = config.out_dim
        self.linear = nn.Linear(3, config.out_dim)

    def forward(self, xyz: Tensor, features: Tensor | None = None) -> Tensor:
        return self.linear(xyz)


class DoublesItsWidth(Undeclared):
    """Outputs twice the width its config field ``out_dim`` declares."""

    plugin_api = ">=1,<2"

    def __init__(self, config: Undeclared.Config) -> None:
        super().__init__(config)
        self.out_dim = 2 * config.out_dim
        self.linear = nn.Linear(3, self.out_dim)


class BuiltForTheFuture(Undeclared):
    plugin_api = ">=2"


def test_missing_or_foreign_plugin_api_is_caught() -> None:
    with pytest.raises(ContractError, match="declares no plugin API"):
        check_component(Undeclared)
    with pytest.raises(ContractError, match="built for gce plugin API >=2"):
        check_component(BuiltForTheFuture)


def test_declared_width_must_match_the_component() -> None:
    with pytest.raises(ContractError, match=r"gives out_dim=4 .* has out_dim=8"):
        check_component(DoublesItsWidth)
