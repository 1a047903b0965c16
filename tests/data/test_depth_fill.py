import numpy as np

from gce.data.depth_fill import fill_missing


def test_holes_in_a_plane_are_filled_with_the_plane_depth():
    depth = np.full((60, 80), 700, np.uint16)
    rng = np.random.default_rng(0)
    depth[rng.random(depth.shape) < 0.1] = 0
    depth[20:24, 30:34] = 0  # a 4×4 hole
    filled = fill_missing(depth)
    assert filled.dtype == np.float32
    assert (filled > 0).all()
    np.testing.assert_allclose(filled, 700.0, atol=0.5)


def test_valid_depth_takes_the_nearest_value_of_its_dilation_cross():
    # IP-Basic dilates the inverted depth over every pixel (not only holes): below 1 m a
    # pixel becomes the nearest depth within the 7-pixel cross, so a slanted plane shifts by
    # up to 3 pixels' worth of slope. This is the reference behaviour AG-Pose trains with.
    _, u = np.mgrid[0:60, 0:80]
    depth = (600 + 2 * u).astype(np.uint16)  # 2 mm per column
    filled = fill_missing(depth)
    np.testing.assert_allclose(filled[5:-5, 5:-5], depth[5:-5, 5:-5] - 6, atol=1.0)
    far = np.full((60, 80), 2500, np.uint16)  # beyond 2 m the cross is 3 px: flat stays flat
    np.testing.assert_allclose(fill_missing(far)[5:-5, 5:-5], 2500, atol=0.5)


def test_empty_columns_above_the_first_valid_pixel_stay_empty():
    depth = np.zeros((40, 30), np.uint16)
    depth[20:, :] = 900
    filled = fill_missing(depth)
    assert (filled[:15] == 0).all()  # IP-Basic does not extrapolate upwards
    assert (filled[25:] > 0).all()
