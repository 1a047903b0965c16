import numpy as np
import torch

from gce.geometry.camera import Intrinsics, backproject, backproject_depth, project

K = Intrinsics(591.0125, 590.16775, 322.525, 244.11084)


def test_matrix_round_trip():
    assert Intrinsics.from_matrix(K.matrix()) == K
    assert K.matrix()[0, 2] == K.cx and K.matrix()[1, 1] == K.fy


def test_backproject_then_project_returns_the_pixel_numpy_and_torch():
    rng = np.random.default_rng(0)
    u, v, z = rng.uniform(0, 640, 50), rng.uniform(0, 480, 50), rng.uniform(0.3, 2.0, 50)
    points = backproject(u, v, z, K)
    np.testing.assert_allclose(project(points, K), np.stack([u, v], -1), atol=1e-9)
    tp = backproject(torch.from_numpy(u), torch.from_numpy(v), torch.from_numpy(z), K)
    assert isinstance(tp, torch.Tensor)
    np.testing.assert_allclose(tp.numpy(), points, atol=1e-12)


def test_no_half_pixel_offset():
    point = backproject(np.array(K.cx), np.array(K.cy), np.array(1.5), K)
    np.testing.assert_allclose(point, [0.0, 0.0, 1.5])
    depth = np.full((4, 5), 2.0)
    cloud = backproject_depth(depth, K)
    assert cloud.shape == (4, 5, 3)
    np.testing.assert_allclose(cloud[3, 4], [(4 - K.cx) * 2 / K.fx, (3 - K.cy) * 2 / K.fy, 2.0])
