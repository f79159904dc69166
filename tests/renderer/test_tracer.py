"""The path tracer: furnace, determinism, rates that leave the expectation alone, pilot counts."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from renderer.geometry import compile_scene
from renderer.scene import load_scene
from renderer.tasks import Task, merge_results, run_tasks, uniform_tasks
from renderer.tracer import STREAM_PILOT, TraceSettings, render_task

EXAMPLES = Path(__file__).parents[2] / "examples"


def furnace_scene(albedo: float, emission: float, two_sided: bool = True, size: int = 8) -> dict:
    """A closed box seen from inside: every wall emits `emission` and reflects `albedo`."""
    return {
        "camera": {"position": [0.1, 0.2, 0.3], "look_at": [0.0, 0.0, -1.0], "vfov_deg": 70.0,
                   "width": size, "height": size},
        "materials": {"wall": {"albedo": [albedo] * 3, "emission": [emission] * 3, "two_sided": two_sided}},
        "shapes": [{"type": "box", "min": [-1, -1, -1], "max": [1, 1, 1], "material": "wall"}],
    }


def furnace_value(albedo: float, emission: float, max_depth: int) -> float:
    """Expected radiance with at most max_depth segments: E (1 + a + ... + a^(D-1))."""
    return emission * sum(albedo ** k for k in range(max_depth))


def furnace_render(albedo: float, size: int, spp: int, rates, seed: int, settings: TraceSettings):
    """Render every pixel of the furnace box; returns (mean radiance, its standard error)."""
    scene = compile_scene(load_scene(furnace_scene(albedo, 1.0, size=size)))
    n = size * size
    px = np.arange(n, dtype=np.int64)
    r = None if rates is None else np.tile(np.array(rates), (n, 1))
    s = render_task(scene, px, np.zeros(n, np.int64), np.full(n, spp, np.int64), r, seed=seed,
                    settings=settings).sums
    mean = s.sum_rgb.sum() / (3 * s.count.sum())
    return mean, np.sqrt(s.variance().sum() / s.count[0]) / n


def group_z(a, b, groups: int = 8) -> np.ndarray:
    """z-scores of the difference of two independent renders' scalar means, summed over each of
    `groups` interleaved pixel groups (sums of many independent terms: near-normal).

    Per-pixel z-scores are no bias test here: with skewed samples (fireflies) a pixel's variance
    estimate correlates with its mean, which biases mean(z) toward the noisier renderer and
    inflates mean(z^2) even when both renderers are unbiased.
    """
    d = a.sum_rgb.mean(axis=1) / a.count - b.sum_rgb.mean(axis=1) / b.count
    se2 = a.variance() / a.count + b.variance() / b.count
    g = np.arange(d.shape[0]) % groups
    return np.bincount(g, d) / np.sqrt(np.bincount(g, se2))


@pytest.fixture(scope="module")
def cornell():
    from pathlib import Path
    return compile_scene(load_scene(Path(__file__).parents[2] / "examples" / "cornell.json"))


@pytest.mark.parametrize("nee", [True, False])
@pytest.mark.parametrize("rates", [None, (3.0, 0.5), (0.4, 2.0, 0.7)])
def test_white_furnace(nee, rates):
    mean, se = furnace_render(0.5, 8, 400, rates, 3, TraceSettings(max_depth=8, nee=nee))
    want = furnace_value(0.5, 1.0, 8)
    assert np.isfinite(mean)
    assert abs(mean - want) < max(4 * se, 1e-12), (mean, want, se)
    assert abs(mean - want) / want < 1e-3 or 4 * se / want > 1e-3


@pytest.mark.parametrize("rr_depth", [5, 100])
def test_furnace_to_1e3(rr_depth):
    """Deep paths, with and without the classic roulette tail: the analytic value holds to 1e-3
    (the sample count makes 4 standard errors smaller than 1e-3 without roulette)."""
    mean, se = furnace_render(0.7, 16, 2000, None, 11, TraceSettings(max_depth=12, rr_depth=rr_depth))
    want = furnace_value(0.7, 1.0, 12)
    assert abs(mean - want) < 4 * se, (mean, want, se)
    if rr_depth == 100:
        assert 4 * se / want < 1e-3
        assert abs(mean - want) / want < 1e-3


def test_same_bytes_however_tiled(cornell):
    """A pixel's samples are a pure function of (seed, pixel, sample index): tiling changes nothing."""
    px = np.arange(5000, 5400, dtype=np.int64)
    one = render_task(cornell, px, np.zeros(400, np.int64), np.full(400, 4, np.int64), None, seed=5)
    a = render_task(cornell, px[::2], np.zeros(200, np.int64), np.full(200, 4, np.int64), None, seed=5)
    b = render_task(cornell, px[1::2], np.zeros(200, np.int64), np.full(200, 4, np.int64), None, seed=5)
    assert np.array_equal(one.sums.sum_rgb[::2], a.sums.sum_rgb)
    assert np.array_equal(one.sums.sum_rgb[1::2], b.sums.sum_rgb)
    assert np.array_equal(one.sums.m2[1::2], b.sums.m2)
    small = render_task(cornell, px, np.zeros(400, np.int64), np.full(400, 4, np.int64), None, seed=5,
                        settings=TraceSettings(chunk_rays=700))
    assert np.array_equal(one.sums.sum_rgb, small.sums.sum_rgb)


def test_same_bytes_when_children_outgrow_the_buffers(cornell):
    """Splitting rates make level_kernel run out of child rows mid-level and resume after the
    buffers grow, at places that depend on the task: the bytes do not."""
    px = np.arange(5000, 5300, dtype=np.int64)
    n = px.shape[0]
    rates = np.tile([6.0, 3.5, 0.7], (n, 1))
    one = render_task(cornell, px, np.zeros(n, np.int64), np.full(n, 3, np.int64), rates, seed=6).sums
    a = render_task(cornell, px[::3], np.zeros(100, np.int64), np.full(100, 3, np.int64), rates[::3], seed=6).sums
    assert np.array_equal(one.sum_rgb[::3], a.sum_rgb) and np.array_equal(one.rays[::3], a.rays)
    assert one.rays.sum() > 8 * 3 * n  # the splitting did happen


def test_sample_ranges_merge_exactly(cornell):
    px = np.arange(20000, 20100, dtype=np.int64)
    n = px.shape[0]
    whole = render_task(cornell, px, np.zeros(n, np.int64), np.full(n, 8, np.int64), None, seed=2).sums
    first = Task(px, np.zeros(n, np.int64), np.full(n, 3, np.int64))
    rest = Task(px, np.full(n, 3, np.int64), np.full(n, 5, np.int64))
    image = cornell.camera.width * cornell.camera.height
    merged, _ = merge_results(image, [first, rest], run_tasks(cornell, [first, rest], seed=2, threads=2))
    np.testing.assert_allclose(merged.sum_rgb[px], whole.sum_rgb, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(merged.m2[px], whole.m2, rtol=1e-9, atol=1e-12)
    assert np.array_equal(merged.count[px], whole.count) and np.array_equal(merged.rays[px], whole.rays)
    # the odd-index half (samples 1, 3, 5, 7) is the same samples however the range is cut
    assert np.array_equal(merged.odd_count[px], np.full(n, 4)) and np.array_equal(whole.odd_count, np.full(n, 4))
    np.testing.assert_allclose(merged.odd_sum_rgb[px], whole.odd_sum_rgb, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(merged.odd_sum2_rgb[px], whole.odd_sum2_rgb, rtol=1e-12, atol=1e-12)
    odd = [render_task(cornell, px, np.full(n, k, np.int64), np.ones(n, np.int64), None, seed=2).sums
           for k in (1, 3, 5, 7)]
    np.testing.assert_allclose(sum(o.sum_rgb for o in odd), whole.odd_sum_rgb, rtol=1e-12, atol=1e-12)


def test_seeds_and_streams_are_independent(cornell):
    px = np.arange(30000, 30200, dtype=np.int64)
    n = px.shape[0]
    args = (np.zeros(n, np.int64), np.full(n, 4, np.int64), None)
    a = render_task(cornell, px, *args, seed=1).sums.sum_rgb
    b = render_task(cornell, px, *args, seed=2).sums.sum_rgb
    c = render_task(cornell, px, *args, seed=1, stream=STREAM_PILOT).sums.sum_rgb
    assert not np.array_equal(a, b) and not np.array_equal(a, c)


@pytest.mark.parametrize("rates", ["split", "roulette", "mixed"])
def test_rates_do_not_change_the_expectation(cornell, rates):
    """Very different rate maps give the same image within a z-score bound."""
    rng = np.random.default_rng(7)
    px = rng.choice(cornell.camera.width * cornell.camera.height, 400, replace=False).astype(np.int64)
    n = px.shape[0]
    if rates == "split":
        r = np.tile([4.0, 2.5, 1.5], (n, 1))
    elif rates == "roulette":
        r = np.tile([0.5, 0.3, 0.6], (n, 1))
    else:
        r = rng.choice([0.3, 0.7, 1.0, 1.5, 3.3, 6.0], size=(n, 3))
    spp = 1024
    base = render_task(cornell, px, np.zeros(n, np.int64), np.full(n, spp, np.int64), None, seed=21).sums
    test = render_task(cornell, px, np.zeros(n, np.int64), np.full(n, spp, np.int64), r, seed=22).sums
    z = group_z(base, test)
    assert np.all(np.abs(z) < 4.0), z
    assert np.mean(z * z) < 2.5, z  # chi^2 with 8 dof / 8: P(> 2.5) ~ 1%


def test_nee_off_converges_to_the_same_image(cornell):
    rng = np.random.default_rng(8)
    px = rng.choice(cornell.camera.width * cornell.camera.height, 400, replace=False).astype(np.int64)
    n = px.shape[0]
    a = render_task(cornell, px, np.zeros(n, np.int64), np.full(n, 256, np.int64), None, seed=1).sums
    b = render_task(cornell, px, np.zeros(n, np.int64), np.full(n, 512, np.int64), None, seed=2,
                    settings=TraceSettings(nee=False)).sums
    z = group_z(a, b)
    assert np.all(np.abs(z) < 4.0), z
    assert np.mean(z * z) < 2.5, z


def test_pilot_sums_are_consistent(cornell):
    px = np.arange(128 * 256, 128 * 256 + 256, dtype=np.int64)  # one image row through the room
    n = px.shape[0]
    m = np.tile([4.0, 3.0, 2.0], (n, 1))
    res = render_task(cornell, px, np.zeros(n, np.int64), np.full(n, 8, np.int64), m, seed=4,
                      stream=STREAM_PILOT, pilot=True)
    p = res.pilot
    assert p.levels == 3
    assert np.all(p.rays[:, 0] == 8)  # camera rays
    assert np.all(p.n_par[:, 1] == 8)  # every camera ray is a level-0 parent
    assert np.all(p.n_int[:, 1:] <= p.n_par[:, 1:])
    # every first intersection spawns m_1 level-1 rays, which are the parents of level 2
    np.testing.assert_array_equal(p.n_par[:, 2], 4 * p.n_int[:, 1])
    np.testing.assert_array_equal(p.n_par[:, 3], 3 * p.n_int[:, 2])
    assert np.all(p.s2_sum >= 0) and np.all(np.isfinite(p.h_sum))
    assert np.array_equal(res.sums.rays, p.rays.sum(axis=1))
    inside = p.n_int[:, 1] > 0
    assert inside.sum() > 200  # most of the row sees the room


def test_uniform_render_matches_threads(cornell):
    tasks = uniform_tasks(cornell.camera.width, cornell.camera.height, 1, tile=64)[:4]
    one = run_tasks(cornell, tasks, seed=9, threads=1)
    two = run_tasks(cornell, tasks, seed=9, threads=2)
    for a, b in zip(one, two):
        assert np.array_equal(a.sums.sum_rgb, b.sums.sum_rgb)


def test_pick_emitter_is_searchsorted():
    """The branch-free binary search picks the first emitter whose cdf exceeds u."""
    from renderer.shade_kernels import _pick_emitter
    from numba import njit

    pick = njit(lambda cdf, u: _pick_emitter(cdf, u))
    rng = np.random.default_rng(3)
    for size in range(1, 18):
        cdf = np.cumsum(rng.random(size))
        cdf /= cdf[-1]
        for u in np.concatenate([rng.random(50), cdf[:-1], [0.0]]):
            assert pick(cdf, u) == np.searchsorted(cdf, u, side="right")


def test_apply_shadows_adds_unblocked_nee_at_roots():
    """Owners >= 0 are child rows; -(k + 1) is the level's own ray k (a classic-roulette vertex)."""
    from renderer.shade_kernels import apply_shadows
    sh_owner = np.array([2, 0, 1, -2], np.int32)
    sh_val = np.array([[1.0, 2.0, 3.0], [10.0, 20.0, 30.0], [100.0, 200.0, 300.0], [1e3, 2e3, 3e3]])
    wt = np.array([0.5, 1.0, 0.25])
    root = np.array([1, 0, 1], np.int32)
    p_wt = np.array([9.0, 2.0])
    p_root = np.array([1, 0], np.int32)
    f_est = np.zeros((2, 3))
    e = np.zeros((3, 3))
    p_e = np.zeros((2, 3))
    apply_shadows(4, np.array([False, True, False, False]), sh_owner, sh_val, wt, root, p_wt, p_root, f_est,
                  True, e, p_e)
    np.testing.assert_array_equal(f_est, [[100.0 + 2e3, 200.0 + 4e3, 300.0 + 6e3], [0.25, 0.5, 0.75]])
    np.testing.assert_array_equal(e, [[0, 0, 0], [100.0, 200.0, 300.0], [1.0, 2.0, 3.0]])
    np.testing.assert_array_equal(p_e, [[0, 0, 0], [1e3, 2e3, 3e3]])


def test_roulette_from_the_first_bounce_keeps_the_expectation(cornell):
    """The classic roulette from the first intersection on (every vertex's NEE taken before it, the
    path ended after it) gives the image of no roulette, within a z-score bound; so does a pilot
    task's bookkeeping of those vertices' NEE, which must leave the estimates the same bytes."""
    rng = np.random.default_rng(9)
    px = rng.choice(cornell.camera.width * cornell.camera.height, 400, replace=False).astype(np.int64)
    n = px.shape[0]
    args = (cornell, px, np.zeros(n, np.int64), np.full(n, 512, np.int64), None)
    base = render_task(*args, seed=31, settings=TraceSettings(rr_depth=100)).sums
    rr = render_task(*args, seed=32, settings=TraceSettings(rr_depth=1)).sums
    assert rr.rays.sum() < 0.8 * base.rays.sum()  # the roulette did act
    z = group_z(base, rr)
    assert np.all(np.abs(z) < 4.0), z
    assert np.mean(z * z) < 2.5, z
    m = np.tile([2.0], (n, 1))
    pargs = (cornell, px[:100], np.zeros(100, np.int64), np.full(100, 4, np.int64), m[:100])
    settings = TraceSettings(rr_depth=2, split_strata=False)  # a pilot's children are independent
    a = render_task(*pargs, seed=3, stream=STREAM_PILOT, pilot=True, settings=settings)
    b = render_task(*pargs, seed=3, stream=STREAM_PILOT, pilot=False, settings=settings)
    assert np.array_equal(a.sums.sum_rgb, b.sums.sum_rgb)
    assert np.array_equal(a.sums.rays, a.pilot.rays.sum(axis=1))


def test_pilot_bookkeeping_leaves_the_samples_alone(cornell):
    """Pilot tasks keep per-ray values for their statistics; the estimates are the same bytes."""
    px = np.arange(40000, 40300, dtype=np.int64)
    n = px.shape[0]
    m = np.tile([3.0, 2.0], (n, 1))
    args = (cornell, px, np.zeros(n, np.int64), np.full(n, 4, np.int64), m)
    a = render_task(*args, seed=3, stream=STREAM_PILOT, pilot=True).sums
    # a pilot's split children are independent (renderer.strata): so are these
    b = render_task(*args, seed=3, stream=STREAM_PILOT, pilot=False,
                    settings=TraceSettings(split_strata=False)).sums
    for name in ("sum_rgb", "count", "mean", "m2", "rays"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


def test_camera_keys_are_sample_keys(cornell):
    """The camera kernel hashes a pixel's key prefix once per run of samples: same keys as rng."""
    from renderer.camera import camera_rays
    from renderer.rng import sample_keys
    px = np.array([5, 5, 5, 9, 5, 7, 7], np.int64)
    smp = np.array([0, 1, 7, 0, 3, 2, 2], np.int64)
    _, _, keys = camera_rays(cornell.camera, 11, 1, px, smp)
    np.testing.assert_array_equal(keys, sample_keys(np.uint64(11), np.uint64(1), px, smp))


def test_unseen_far_geometry_leaves_the_image_alone():
    # Regression: ray offsets were 1e-5 of the whole scene's diagonal, so a 2e5-unit quad behind
    # the camera, facing away and black from behind, made the box's bounces leave its walls 2.8
    # units out and the image lost half its light. Offsets now follow each triangle's own size.
    doc = json.loads((EXAMPLES / "cornell.json").read_text())
    doc["camera"]["width"] = doc["camera"]["height"] = 12
    far = json.loads(json.dumps(doc))
    far["materials"]["far_back"] = {"albedo": [0.5, 0.5, 0.5], "two_sided": False}
    S = 1e5
    far["shapes"].append({"type": "quad", "corner": [-S, -S, 1000.0], "edge_u": [2 * S, 0, 0],
                          "edge_v": [0, 2 * S, 0], "material": "far_back"})
    images = []
    for d in (doc, far):
        scene = compile_scene(load_scene(d))
        tasks = uniform_tasks(12, 12, 16)
        sums, _ = merge_results(144, tasks, run_tasks(scene, tasks, 7, TraceSettings(max_depth=8)))
        images.append(sums.image())
    assert images[0].mean() > 0.05
    np.testing.assert_allclose(images[1], images[0], rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("r1", [3.0, 2.5])
def test_stratified_split_children_keep_the_expectation_and_lower_the_variance(cornell, r1):
    """A split's children in strata (renderer.strata, the default) against independent ones at
    the same rates: the same image within a z-score bound over many samples, with less variance
    per camera sample over the pixels (the Cornell box's walls, lit through the first bounce)."""
    rng = np.random.default_rng(21)
    px = rng.choice(cornell.camera.width * cornell.camera.height, 400, replace=False).astype(np.int64)
    n = px.shape[0]
    rates = np.tile([r1, 1.0], (n, 1))
    args = (cornell, px, np.zeros(n, np.int64), np.full(n, 256, np.int64), rates)
    strat = render_task(*args, seed=41).sums
    plain = render_task(*args, seed=42, settings=TraceSettings(split_strata=False)).sums
    z = group_z(strat, plain)
    assert np.all(np.abs(z) < 4.0), z
    assert np.mean(z * z) < 2.5, z
    assert strat.variance().sum() < 0.9 * plain.variance().sum()  # measured 0.73-0.84 (3 seed pairs)
