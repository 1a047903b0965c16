import pytest
import torch

from gce.errors import DataError
from gce.models.shape_init import init_prototype, kmeans_pp_prototype


def _clouds(seed=0, count=4, points=40):
    g = torch.Generator().manual_seed(seed)
    return [
        torch.randn(points, 3, generator=g) * torch.tensor([1.0, 0.5, 0.2]) for _ in range(count)
    ]


def test_kmeans_pp_invariant_to_instance_and_point_order():
    clouds = _clouds()
    reference = init_prototype(clouds, 16, "kmeans++", seed=3)
    shuffled = [c[torch.randperm(len(c))] for c in reversed(clouds)]
    assert torch.equal(init_prototype(shuffled, 16, "kmeans++", seed=3), reference)
    assert not torch.equal(init_prototype(clouds, 16, "kmeans++", seed=4), reference)


def test_kmeans_pp_recovers_separated_clusters():
    g = torch.Generator().manual_seed(0)
    centres = torch.tensor([[0.0, 0, 0], [5, 0, 0], [0, 5, 0], [0, 0, 5]])
    points = (centres[:, None] + 0.01 * torch.randn(4, 50, 3, generator=g)).reshape(-1, 3)
    found = kmeans_pp_prototype(points, 4, seed=0, iterations=3)
    distance = torch.cdist(found, centres).min(0).values
    assert distance.max() < 0.05  # one centre per cluster, at its mean


def test_kmeans_pp_needs_enough_points():
    with pytest.raises(DataError, match="k-means"):
        kmeans_pp_prototype(torch.randn(5, 3), 8)


def test_medoid_and_random_pick_training_shapes():
    clouds = _clouds(points=16)
    clouds.append(clouds[0] * 10)  # an outlier shape is never the medoid
    medoid = init_prototype(clouds, 16, "medoid")
    assert any(torch.equal(medoid.sort(0).values, c.sort(0).values) for c in clouds[:-1])
    picked = init_prototype(clouds, 16, "random", seed=5)
    assert any(torch.equal(picked.sort(0).values, c.sort(0).values) for c in clouds)
    assert init_prototype(clouds, 8, "random", seed=5).shape == (8, 3)
