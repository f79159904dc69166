"""bench/v0_twins.py: camera-sample twins keep their original's later random numbers."""
import numpy as np

from bench.report import scenes
from bench.v0_twins import twin_differences, windowed


def test_a_twin_at_its_own_position_is_its_original_and_moved_twins_differ_only_in_position():
    """With offset 0 the twin is the original ray for ray (same key, same position): D is 0 to
    the bit. Moved, D is finite and >= 0, and the pairs' rays are counted for both renders."""
    sc = scenes.load("cornell", size=(16, 16))
    D0, rays0 = twin_differences(sc, 2, offset=0)
    assert D0.shape == (256, 2) and np.all(D0 == 0.0) and rays0 > 2 * 2 * 256
    D, rays = twin_differences(sc, 2)
    assert np.all(np.isfinite(D)) and np.all(D >= 0) and D.sum() > 0
    # the same later random numbers: on the box's smooth walls a twin's estimate is far closer to
    # its original's than an independent sample's is (the median pixel's D against its variance
    # per sample from 64 uniform samples: measured 0.04-0.05 over three seeds; the mean is ~1,
    # the edges' and the light's pixels, where the twins' paths part)
    var = scenes.uniform_sums(sc, 64, 9).variance()
    assert np.median(D.mean(axis=1)) < 0.2 * np.median(var)


def test_the_window_mean_is_a_box_average_clipped_at_the_edges():
    x = np.arange(16.0)
    w = windowed(x, 4, 4, 3)
    assert w[5] == np.mean([0, 1, 2, 4, 5, 6, 8, 9, 10]) and w[0] == np.mean([0, 1, 4, 5])
    assert np.array_equal(windowed(x, 4, 4, 1), x)
