"""The pilot's samples in the image (renderer.reuse): weights blind to the pixel's own pilot, an
unbiased image, and a plan that counts the pilot's part."""
from __future__ import annotations

import numpy as np
import pytest

from renderer.accum import SampleSums
from renderer.budget import Tolerance
from renderer.reuse import MIN_HITS, combine, neighbour_sum, pilot_share

W = H = 12
N_PIX = W * H


def sums_of(x: np.ndarray) -> SampleSums:
    """SampleSums of scalar camera samples x (n, k), every channel the same, 4 rays per sample."""
    n, k = x.shape
    s = SampleSums.zeros(n)
    s.count[:] = k
    s.mean[:] = x.mean(axis=1)
    s.m2[:] = ((x - x.mean(axis=1, keepdims=True)) ** 2).sum(axis=1)
    s.sum_rgb[:] = x.sum(axis=1)[:, None]
    s.sum2_rgb[:] = (x ** 2).sum(axis=1)[:, None]
    s.rays[:] = 4 * k
    return s


def heavy(rng, n: int, k: int, mean: np.ndarray) -> np.ndarray:
    """(n, k) samples with the given per-pixel means: exponential, and a bright one now and then
    (probability 0.05, 6x the mean): the firefly that correlates a pixel's mean and spread."""
    hit = rng.random((n, k)) < 0.05
    x = np.where(hit, 6.0, rng.exponential((1.0 - 0.05 * 6.0) / 0.95, (n, k)))
    return x * mean[:, None]


def merge(a: SampleSums, b: SampleSums) -> SampleSums:
    out = SampleSums.zeros(a.count.shape[0])
    idx = np.arange(a.count.shape[0])
    out.merge_into(idx, a)
    out.merge_into(idx, b)
    return out


@pytest.mark.parametrize("mode,value", [("image_relmse", 1e-3), ("pixel_relative", 0.05),
                                        ("pixel_absolute", 0.01)])
def test_a_pixels_weights_do_not_move_when_its_own_pilot_does(mode, value):
    rng = np.random.default_rng(1)
    mean = rng.uniform(0.2, 2.0, N_PIX)
    x1, xl = heavy(rng, N_PIX, 4, mean), heavy(rng, N_PIX, 4, mean)
    first, rest = sums_of(x1), sums_of(xl)
    base = pilot_share(first, merge(first, rest), W, H, mode, value, 0.1, 1e-2)
    assert np.all(np.isfinite(base.weight_first)) and np.all(np.isfinite(base.var))
    assert 0 < base.weight.max() <= 8 / 9 and base.weight_first.max() <= 4 / 5
    assert np.mean(base.weight > 0) > 0.5
    for p in (0, 13, 77, N_PIX - 1):  # a corner, the interior, an edge
        y1, yl = x1.copy(), xl.copy()
        y1[p], yl[p] = [40.0, 0.0, 0.0, 3.0], [0.0, 9.0, 0.0, 0.0]  # its own pilot, fireflies and all
        f2, r2 = sums_of(y1), sums_of(yl)
        moved = pilot_share(f2, merge(f2, r2), W, H, mode, value, 0.1, 1e-2)
        assert moved.weight_first[p] == base.weight_first[p], (mode, p)
        assert moved.weight_rest[p] == base.weight_rest[p], (mode, p)
        assert base.weight[p] == 0 or moved.var[p] != base.var[p]  # the plan sees its own spread
        # ... while its neighbours' weights do move (they look at p's data)
        if mode != "pixel_absolute":
            assert not np.array_equal(moved.weight_first, base.weight_first)


def test_weights_vanish_where_the_neighbours_saw_too_few_hits():
    """A rare event: neighbours with nothing but zeros give no weight (the pixel's own bright pilot
    would otherwise carry its value alone)."""
    x = np.zeros((N_PIX, 4))
    x[5 * W + 5, 0] = 100.0
    s = sums_of(x)
    share = pilot_share(s, s, W, H, "pixel_relative", 0.05, 0.1, 1e-2)
    assert share.weight[5 * W + 5] == 0.0
    assert np.all(neighbour_sum(np.ones(N_PIX), W, H)[[0, 5 * W + 5]] == [3, 8])
    y = np.full((N_PIX, 4), 1.0) + np.random.default_rng(0).normal(0, 0.1, (N_PIX, 4))
    ok = pilot_share(sums_of(y), sums_of(y), W, H, "pixel_relative", 0.05, 0.1, 1e-2)
    assert np.all(ok.weight > 0) and MIN_HITS < 32


def test_the_image_mixing_pilot_and_final_is_unbiased_over_seeds():
    """z-test over 1500 seeds on heavy-tailed pixels: the plan's N depends on each pixel's own
    pilot (its spread, as a real plan's does), the final samples are fresh; the mixed value
    averages to the true mean. The same mix with a weight from the pixel's own pilot (inverse
    variance, the tempting rule) fails the same test: the test can see the bias it guards."""
    rng = np.random.default_rng(7)
    mean = np.linspace(0.3, 1.5, N_PIX)
    seeds = 1500
    fair, own = np.zeros(N_PIX), np.zeros(N_PIX)
    fair2 = np.zeros(N_PIX)
    w_mean = 0.0
    for _ in range(seeds):
        first, rest = sums_of(heavy(rng, N_PIX, 4, mean)), sums_of(heavy(rng, N_PIX, 4, mean))
        pilot = merge(first, rest)
        share = pilot_share(first, pilot, W, H, "image_relmse", 0.1, 0.1, 1e-2)
        w_mean += float(share.weight.mean()) / seeds
        # N from the pixel's own pilot: more samples where it looked noisy
        N = np.clip(np.ceil(4 + 4 * pilot.variance() / mean ** 2), 1, 64).astype(int)
        k = int(N.max())
        y = heavy(rng, N_PIX, k, mean)
        y_mean = np.array([y[i, :N[i]].mean() for i in range(N_PIX)])
        final = SampleSums.zeros(N_PIX)
        final.count[:] = N
        final.sum_rgb[:] = (y_mean * N)[:, None]
        v = combine(first, rest, final, share)[:, 0]
        fair += v
        fair2 += v * v
        # the tempting rule: inverse-variance weight from the pixel's own pilot
        var_own = np.maximum(pilot.variance(), 1e-6) / 8
        w_own = (1 / var_own) / (1 / var_own + N / np.maximum(pilot.variance(), 1e-6))
        own += w_own * pilot.mean + (1 - w_own) * y_mean
    m = fair / seeds
    se = np.sqrt(np.maximum(fair2 / seeds - m * m, 0) / seeds)
    z = (m - mean) / se
    # pooled over all pixels: sum of z / sqrt(n) is N(0, 1) if every pixel is unbiased
    z_all = float(z.sum() / np.sqrt(N_PIX))
    z_own = float(((own / seeds - mean) / se).sum() / np.sqrt(N_PIX))
    print(f"mixed image over {seeds} seeds (mean pilot weight {w_mean:.2f}): pooled z = {z_all:.2f}; "
          f"own-pilot weight z = {z_own:.1f}")
    assert w_mean > 0.2  # the pilot carries a real share of the value
    assert abs(z_all) < 4.0 and np.max(np.abs(z)) < 5.0
    assert z_own < -8.0


def test_the_plan_counts_the_pilot_and_renders_less(example_pilot):
    """On the Cornell box: with the pilot in the value the final stage plans fewer rays for the
    same predicted error, and that prediction (pilot's part included) meets the target."""
    import dataclasses

    from renderer.job import schedule

    first, merged, stats, job = example_pilot
    off = schedule(merged, stats, 32, 32, dataclasses.replace(job, reuse_pilot=False))
    on = schedule(merged, stats, 32, 32, job, first=first)
    assert on.plan.pilot is not None and off.plan.pilot is None
    assert on.plan.total_rays < 0.97 * off.plan.total_rays
    assert on.plan.predicted_error == pytest.approx(job.tolerance.value, rel=0.05)
    assert np.all(np.isfinite(on.plan.value_variance())) and np.all(on.plan.N >= 1)


@pytest.fixture
def example_pilot():
    from conftest import example_scene
    from renderer.job import JobSettings, more_pilot, pilot_tasks
    from renderer.tasks import merge_results, run_tasks

    scene = example_scene("cornell", 32)
    job = JobSettings(tolerance=Tolerance(mode="image_relmse", value=2e-3))
    tasks = pilot_tasks(32, 32, job)
    res = run_tasks(scene, tasks, 3)
    first = merge_results(32 * 32, tasks, res)[0]
    merged = merge_results(32 * 32, tasks, res, levels=len(job.pilot_rates))
    more = more_pilot(merged[0], 32, 32, job)
    if more:
        merged = merge_results(32 * 32, more, run_tasks(scene, more, 3), into=merged)
    return first, merged[0], merged[1], job
