"""Priors: the Table 2 switches, the bank they read, and the contract."""

from __future__ import annotations

import pytest
import torch

from gce.models import priors
from gce.registry import get_registry
from gce.testing import check_prior

ROWS = {
    "none": (None, False, False),
    "instance_geometry": ("instance", True, False),
    "mean_shape_semantic": ("mean_shape", False, True),
    "mean_shape_geo_semantic": ("mean_shape", True, True),
    "instance_semantic": ("instance", True, True),
}


@pytest.mark.parametrize("name", ROWS)
def test_table2_rows(name: str) -> None:
    cls = get_registry().get("gce.priors", name)
    assert (cls.points, cls.geometry, cls.semantic) == ROWS[name]
    check_prior(cls, cls.Config(semantic_dim=16), name=name)


def test_prior_reads_the_bound_bank() -> None:
    bank = priors.SyntheticShapeBank(num_categories=3, num_points=20, semantic_dim=8, seed=1)
    prior = priors.InstanceSemanticPrior(priors.PriorConfig(semantic_dim=8))
    prior.bind(bank)
    observed, category = torch.randn(2, 50, 3) * 0.1, torch.tensor([0, 2])
    out = prior(observed, category)
    torch.testing.assert_close(out.xyz, bank.reconstruct(observed, category))
    torch.testing.assert_close(out.semantic, bank.semantics[category])
    mean = priors.MeanShapeSemanticPrior(priors.PriorConfig(semantic_dim=8))
    mean.bind(bank)
    torch.testing.assert_close(mean(observed, category).xyz, bank.prototypes[category])
    assert "bank" not in dict(prior.named_modules())  # the bank is not part of the weights
    assert prior.state_dict() == {}


def test_semantic_width_mismatch_is_reported() -> None:
    prior = priors.InstanceSemanticPrior(priors.PriorConfig(semantic_dim=384))
    with pytest.raises(ValueError, match="set the prior's semantic_dim to 8"):
        prior.bind(priors.SyntheticShapeBank(semantic_dim=8))


def test_no_prior_returns_nothing() -> None:
    out = priors.NoPrior(priors.PriorConfig())(torch.randn(1, 5, 3), torch.tensor([0]))
    assert out.xyz is None and out.semantic is None
