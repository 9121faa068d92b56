"""The tube generator's truth (ctbundle.phantoms._tube)."""

import numpy as np

from ctbundle.phantoms._tube import _truth_centres


def test_a_fanout_that_swings_out_of_the_image_and_back_keeps_its_centres():
    # a straight filament up the image whose low fan-out starts far away above the image's top, outside it, and
    # comes down beside it to turn back up into the first slice (relax_fanouts bends only what the image sees:
    # beyond it a fan-out may swing far); the centres were all lost where the line's first z was above its last
    h, shape = 0.5, (41, 21, 21)
    s = np.linspace(0.0, 20.0, 401)
    line = np.column_stack([s, np.full_like(s, 5.0), np.full_like(s, 5.0)])
    swing = np.column_stack([np.r_[np.linspace(30.0, -3.0, 20), np.linspace(-3.0, -0.01, 20)],
                             np.r_[np.full(20, 80.0), np.linspace(80.0, 5.0, 20)], np.full(40, 5.0)])
    world = [np.vstack([swing, line])]
    regions = [np.r_[np.zeros(40, int), np.ones(401, int)]]
    c = _truth_centres(world, regions, shape, h)
    assert list(c.z) == list(range(41))  # every slice, once, in order
    assert np.allclose(c.y, 10.0) and np.allclose(c.x, 10.0)
