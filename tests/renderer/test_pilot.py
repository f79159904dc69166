"""Pilot estimators (renderer.pilot) on simulated pilots: convergence, lumping, levels, defaults."""
import numpy as np
import pytest

from renderer.accum import PilotSums, SampleSums
from renderer.budget import Tolerance, plan
from renderer.pilot import PilotSettings, choose_levels, level_stats
from renderer.variance import variance
from synthetic_tree import Scene, pilot_sums

M = (4, 4, 3)


def test_estimators_converge_to_exact_moments():
    sc = Scene()
    ss, ps = pilot_sums([sc], np.zeros(1, int), 30_000, M, np.random.default_rng(2), t=(1, 2, 2, 3))
    st = level_stats(ss, ps, M, 1, 1, np.array([0]))
    assert st.V0[0] == pytest.approx(sc.V0, rel=0.08)
    np.testing.assert_allclose(st.Vs[0], sc.Vs, rtol=0.08)
    np.testing.assert_allclose(st.Hs[0], sc.Hs, rtol=0.05)
    np.testing.assert_allclose(st.p[0], sc.p, rtol=0.02)
    np.testing.assert_allclose(st.t[0], [1, 2, 2, 3], rtol=1e-12)
    assert st.I[0] == pytest.approx(sc.I, rel=0.02)
    # without the correction for the pilot's own splitting V_0 would be off by ~2.8x
    S0 = ss.variance()[0]
    assert S0 > 2 * sc.V0


def test_lumped_levels_equal_rate_one_below():
    sc = Scene()
    ss, ps = pilot_sums([sc], np.zeros(1, int), 2000, M, np.random.default_rng(4))
    st = level_stats(ss, ps, M, 1, 1, np.array([0]))
    two = st.lumped(2)
    r = np.array([[2.5, 0.4]])
    full = variance(st.V0, st.Vs, st.Hs, st.p, np.c_[r, np.ones((1, 1))])
    assert variance(two.V0, two.Vs, two.Hs, two.p, r)[0] == pytest.approx(full[0], rel=1e-12)
    assert two.t.shape == (1, 3) and two.Vs.shape == (1, 2)


def _stats_with_deep_share(share3):
    n, L = 16, 3
    ps = PilotSums.zeros(n, L)
    ss = SampleSums.zeros(n)
    ss.count[:], ss.mean[:], ss.m2[:] = 64, 1.0, 63.0
    ps.rays[:, 0] = 64
    for i, s2 in zip((1, 2, 3), (4.0, 1.0, share3)):
        ps.n_par[:, i] = 64 * 4 ** (i - 1)
        ps.n_int[:, i] = ps.n_par[:, i]
        ps.s2_sum[:, i] = s2 * ps.n_int[:, i]
        ps.h_sum[:, i] = 0.5 * ps.n_int[:, i]
        ps.rays[:, i] = 4 * ps.n_int[:, i]
    return level_stats(ss, ps, (4, 4, 4), 4, 4, np.arange(n))


def test_choose_levels_stops_where_variance_ends():
    assert choose_levels(_stats_with_deep_share(1e-6)) == 2
    assert choose_levels(_stats_with_deep_share(1.0)) == 3
    # too few intersections to model level 3 apart
    assert choose_levels(_stats_with_deep_share(1.0), min_intersections=1e9) == 1


def test_tile_subset_and_pixels_without_samples_get_the_prior():
    sc = Scene()
    W, H = 8, 8
    pixels = np.array([9, 10, 11, 17, 18, 19])
    ss, ps = pilot_sums([sc], np.zeros(pixels.size, int), 64, M, np.random.default_rng(6))
    for acc, names in ((ss, ("count", "mean", "m2")), (ps, ("s2_sum", "h_sum", "n_int", "n_par", "rays"))):
        for name in names:
            getattr(acc, name)[3] = 0  # pixel 17: not sampled
    st = level_stats(ss, ps, M, W, H, pixels)
    for name in ("V0", "Vs", "Hs", "p", "t", "I"):
        assert np.all(np.isfinite(getattr(st, name)))
    assert st.V0[3] > 0 and st.p[3, 0] == pytest.approx(st.p[4, 0], rel=0.3)


def test_rejects_inconsistent_inputs():
    ss, ps = SampleSums.zeros(4), PilotSums.zeros(4, 2)
    with pytest.raises(ValueError, match="m_i must be >= 2"):
        level_stats(ss, ps, (1, 2), 2, 2, np.arange(4))
    with pytest.raises(ValueError, match="distinct flat indices"):
        level_stats(ss, ps, (2, 2), 2, 2, np.array([0, 1, 2, 2]))
    with pytest.raises(ValueError, match="odd"):
        PilotSettings(window=4)


def block_image(W=24):
    """Five ray trees in 8 x 8 blocks: the image of the PilotSettings measurement."""
    scenes = [Scene(), Scene(smooth=True), Scene(seed=3), Scene(seed=11, bright=40), Scene(seed=5, sky=0.0)]
    yy, xx = np.divmod(np.arange(W * W), W)
    return scenes, ((xx // 8) + 2 * (yy // 8)) % len(scenes)


def achieved_over_tau(scenes, pix_scene, W, P, settings, seed):
    """True Var/N over tau per pixel, with the plan made from a P-sample pilot."""
    ss, ps = pilot_sums(scenes, pix_scene, P, M, np.random.default_rng(seed))
    st = level_stats(ss, ps, M, W, W, np.arange(pix_scene.size), settings)
    pl = plan(st, Tolerance(mode="pixel_absolute", value=0.05))
    ex = lambda a: np.array([getattr(scenes[k], a) for k in pix_scene])  # noqa: E731
    true_var = variance(ex("V0"), ex("Vs"), ex("Hs"), ex("p"), pl.rates)
    return true_var / pl.N / pl.tau


def test_default_shrinkage_calibrates_small_pilots():
    """The measurement behind PilotSettings' defaults, at 8 pilot samples (2 seeds): without
    pooling the mean achieved variance is several times the target; with the defaults it is
    near 1 and far fewer pixels exceed 2 tau."""
    scenes, pix_scene = block_image()
    none = PilotSettings(window=1, prior_samples=0, camera_prior_samples=0, image_samples=0,
                         relative_floor=0.01)
    e_none = np.concatenate([achieved_over_tau(scenes, pix_scene, 24, 8, none, s) for s in (100, 101)])
    e_dflt = np.concatenate([achieved_over_tau(scenes, pix_scene, 24, 8, PilotSettings(), s)
                             for s in (100, 101)])
    assert e_none.mean() > 2.0
    assert 0.7 < e_dflt.mean() < 1.4
    assert (e_dflt > 2).mean() < 0.6 * (e_none > 2).mean()


def test_relative_value_is_bounded_by_the_pixels_own_samples():
    """A dark pixel beside an emitter: pooling lends it the light's value; its own pilot
    samples bound what I_low (the value pixel_relative's target scales with) may be."""
    W, H, n_s = 5, 5, 6
    ss, ps = SampleSums.zeros(W * H), PilotSums.zeros(W * H, 1)
    rng = np.random.default_rng(3)
    for j in range(W * H):
        bright = j % W < 2  # the two left columns see the light
        f = rng.normal(20.0 if bright else 0.06, 2.0 if bright else 0.02, n_s)
        ss.count[j], ss.mean[j], ss.m2[j] = n_s, f.mean(), ((f - f.mean()) ** 2).sum()
    ps.rays[:, 0] = n_s
    st = level_stats(ss, ps, (2,), W, H, np.arange(W * H))
    dark_edge = np.arange(2, W * H, W)  # column 2: pooled with the light
    se = np.sqrt(ss.m2 / (n_s * (n_s - 1)))
    assert np.all(st.I[dark_edge] > 1.0)  # what pooling alone would scale the target with
    assert np.all(st.I_low[dark_edge] <= ss.mean[dark_edge] + 3 * se[dark_edge] + 1e-12)
    far = np.arange(4, W * H, W)
    np.testing.assert_array_less(ss.mean[far] - 3 * se[far], st.I_low[far])
    bright = np.arange(0, W * H, W)
    assert np.all(st.I_low[bright] > 10.0)
    # all-zero pilots are not bounded by their own (zero) samples
    ss.mean[dark_edge] = ss.m2[dark_edge] = 0.0
    st = level_stats(ss, ps, (2,), W, H, np.arange(W * H))
    assert np.all(st.I_low[dark_edge] > 0.0)


def test_a_quiet_pixel_beside_a_seen_one_pools_without_it():
    """Columns 0 and 1 see a light (half their samples see 20), column 2 is their neighbour,
    which the outline rays found quiet (renderer.emitter_edges.outline_cells): there V_0 and I
    leave the seen columns out of their windows, as if they were not in the image; every other
    pixel, and the whole image without quiet pixels, pool as before."""
    W, H, n_s = 6, 6, 6
    ss, ps = SampleSums.zeros(W * H), PilotSums.zeros(W * H, 1)
    rng = np.random.default_rng(5)
    col = np.arange(W * H) % W
    for j in range(W * H):
        f = (20.0 * (rng.random(n_s) < 0.5) if col[j] < 2 else np.zeros(n_s)) + rng.normal(0.06, 0.02, n_s)
        ss.count[j], ss.mean[j], ss.m2[j] = n_s, f.mean(), ((f - f.mean()) ** 2).sum()
    ps.rays[:, 0] = n_s
    seen, quiet = col < 2, col == 2
    plain = level_stats(ss, ps, (2,), W, H, np.arange(W * H))
    masked = level_stats(ss, ps, (2,), W, H, np.arange(W * H), outline=(quiet, seen))
    assert np.all(plain.V0[quiet] > 5.0) and np.all(plain.I[quiet] > 1.0)  # borrowed the light
    assert np.all(masked.V0[quiet] < 0.01) and np.all(masked.I[quiet] < 0.2)
    for name in ("V0", "I", "I_low", "Vs", "dof"):
        np.testing.assert_array_equal(getattr(masked, name)[~quiet], getattr(plain, name)[~quiet], err_msg=name)
    # the quiet pixels' V_0 is what the image without the light's columns pools there
    keep = col >= 2
    sub = SampleSums.zeros(int(keep.sum()))
    sub.count[:], sub.mean[:], sub.m2[:] = ss.count[keep], ss.mean[keep], ss.m2[keep]
    sp = PilotSums.zeros(int(keep.sum()), 1)
    sp.rays[:, 0] = n_s
    alone = level_stats(sub, sp, (2,), W - 2, H, np.arange(int(keep.sum())))
    np.testing.assert_allclose(masked.V0[quiet], alone.V0[col[keep] == 2], rtol=0.15)
    np.testing.assert_allclose(masked.I[quiet], alone.I[col[keep] == 2], rtol=0.15)
    none = level_stats(ss, ps, (2,), W, H, np.arange(W * H), outline=(np.zeros(W * H, bool), seen))
    np.testing.assert_array_equal(none.V0, plain.V0)


def one_level_pilot(W, P, child, rng):
    """Pilot sums of a W x W image of one-level trees: each camera sample's first intersection
    (p_1 = 1) spawns m = 2 children with values child(pixel_index (n, P, 2), rng), F = their mean."""
    n = W * W
    Z = child(np.broadcast_to(np.arange(n)[:, None, None], (n, P, 2)), rng)
    F = Z.mean(axis=2)
    ss, ps = SampleSums.zeros(n), PilotSums.zeros(n, 1)
    ss.count[:], ss.mean[:] = P, F.mean(axis=1)
    ss.m2[:] = ((F - ss.mean[:, None]) ** 2).sum(axis=1)
    ss.sum_rgb[:] = F.sum(axis=1)[:, None]
    s2 = Z.var(axis=2, ddof=1)
    ps.s2_sum[:, 1], ps.h_sum[:, 1] = s2.sum(axis=1), (Z.mean(axis=2) ** 2 - s2 / 2).sum(axis=1)
    ps.n_int[:, 1] = ps.n_par[:, 1] = P
    ps.rays[:, 0], ps.rays[:, 1] = P, 2 * P
    return ss, ps


def test_rare_hits_borrow_from_wider_windows():
    """Hard case 2 in miniature: children are 0 except a rare hit of 100 (rate 0.08-0.16% per
    child, smooth across the image), so a 128-sample pilot holds 0.2-0.4 hits per pixel and ~4-8
    per 5 x 5 window. Pooled by samples the typical pixel predicts 0; topped up to prior_hits
    hits from wider windows it predicts its true Var[F] = q a^2 (1 - q)."""
    W, P, a = 16, 128, 100.0
    rate = 8e-4 * (1 + np.arange(W * W) % W / W)  # per child, rising left to right

    def hit(px, rng):
        return a * (rng.random(px.shape) < rate[px])

    true = rate * a ** 2 * (1 - rate)
    ones = np.ones((W * W, 1))
    ratios = {}
    for label, s in (("hits", PilotSettings()), ("samples", PilotSettings(prior_hits=0, pixel_hits=0))):
        r = []
        for seed in (1, 2, 3):
            ss, ps = one_level_pilot(W, P, hit, np.random.default_rng(seed))
            st = level_stats(ss, ps, (2,), W, W, np.arange(W * W), s)
            r.append(variance(st.V0, st.Vs, st.Hs, st.p, ones) / true)
        ratios[label] = np.median(r, axis=1)
    assert np.all(ratios["samples"] < 0.2), ratios  # most pixels saw no hit: predicted ~0
    assert np.all((0.5 < ratios["hits"]) & (ratios["hits"] < 2.0)), ratios


def test_hit_pooling_changes_nothing_where_the_pilot_sees_plenty():
    """Every child nonzero (exponential): every pixel and window has its hits, nothing is lent,
    and the statistics are bit-identical to sample-based pooling."""
    W = 12

    def every_child(px, rng):
        return rng.exponential(1 + px % 5, px.shape)

    ss, ps = one_level_pilot(W, 8, every_child, np.random.default_rng(7))
    on = level_stats(ss, ps, (2,), W, W, np.arange(W * W))
    off = level_stats(ss, ps, (2,), W, W, np.arange(W * W), PilotSettings(prior_hits=0, pixel_hits=0))
    assert on.hits.min() >= PilotSettings().pixel_hits
    for name in ("V0", "Vs", "Hs", "p", "t", "I", "I_low", "dof"):
        np.testing.assert_array_equal(getattr(on, name), getattr(off, name), err_msg=name)


def test_statistics_do_not_depend_on_the_thread_count(monkeypatch):
    """The pooled ratios run on a thread pool (renderer.workpool): the same bytes on 1 thread as
    on 3, with rare hits borrowed (the chain of wider windows, shared between the threads)."""
    monkeypatch.setattr("renderer.workpool.MIN_PARALLEL_PIXELS", 0)  # threads at this small size too
    W, P = 16, 16
    rate = 2e-3 * (1 + np.arange(W * W) % W / W)

    def hit(px, rng):
        return 50.0 * (rng.random(px.shape) < rate[px]) + rng.exponential(0.1, px.shape)

    ss, ps = one_level_pilot(W, P, hit, np.random.default_rng(4))
    one = level_stats(ss, ps, (2,), W, W, np.arange(W * W), PilotSettings(threads=1))
    three = level_stats(ss, ps, (2,), W, W, np.arange(W * W), PilotSettings(threads=3))
    for name in ("V0", "Vs", "Hs", "p", "t", "I", "I_low", "dof", "hits"):
        np.testing.assert_array_equal(getattr(one, name), getattr(three, name), err_msg=name)
    with pytest.raises(ValueError, match="threads"):
        PilotSettings(threads=0)


def test_ratio_is_zero_where_the_denominator_is_not_positive():
    from renderer.pooling import ratio

    num = np.array([1.0, 2.0, -3.0, 4.0, 0.0])
    den = np.array([2.0, 0.0, 4.0, -1.0, 0.0])
    np.testing.assert_array_equal(ratio(num, den), [0.5, 0.0, -0.75, 0.0, 0.0])
    assert float(ratio(3.0, 0.0)) == 0.0 and float(ratio(3.0, 1.5)) == 2.0


def test_hit_chain_on_a_tile_subset_matches_the_whole_image_rows():
    """The hit chain climbs wider windows only at the rows still short of hits (BoxSums.at): on a
    subset of the image's pixels in scrambled order it gives what the same pixels get when
    their values sit in an image of their own, in order (the two take different box-sum paths:
    scatter and per-row sums against the in-order image pass)."""
    W, P = 24, 8
    rate = 4e-3 * (1 + np.arange(W * W) % W / W)

    def hit(px, rng):
        return 80.0 * (rng.random(px.shape) < rate[px])

    ss, ps = one_level_pilot(W, P, hit, np.random.default_rng(9))
    whole = level_stats(ss, ps, (2,), W, W, np.arange(W * W))
    order = np.random.default_rng(1).permutation(W * W)
    pick = lambda acc: type(acc)(**{k: v[order] for k, v in vars(acc).items()})  # noqa: E731
    scrambled = level_stats(pick(ss), pick(ps), (2,), W, W, order)
    assert np.any(whole.hits < PilotSettings().pixel_hits)  # the chain is exercised
    for name in ("V0", "Vs", "Hs", "I"):
        np.testing.assert_allclose(getattr(scrambled, name), getattr(whole, name)[order], rtol=1e-12,
                                   err_msg=name)


def test_small_images_are_scheduled_on_the_calling_thread():
    """Below MIN_PARALLEL_PIXELS the pieces' own cost is smaller than the threads' (workpool)."""
    from renderer.workpool import MIN_PARALLEL_PIXELS, threads_for
    assert threads_for(MIN_PARALLEL_PIXELS - 1, 4) == 1
    assert threads_for(MIN_PARALLEL_PIXELS, 4) == 4 and threads_for(MIN_PARALLEL_PIXELS, None) >= 1


def test_shrink_kernel_is_the_numpy_formula_bit_for_bit():
    """Shrinker's last steps run in one kernel (pooling_kernels.shrink_into); they are the
    module's formula, prior = (num_w + k_img img + lent_w up) / (den_w + k_img + lent_w) and
    (num + k prior) / (den + k), k = k_pix + lent_p, 0 where a denominator is not positive, the
    same bytes as those numpy passes: on the whole image in order (shrink_image_into) and on a
    scrambled subset, with something borrowed (per-pixel lent_w, up, lent_p) and with nothing."""
    from renderer.pooling import BoxSums, ratio
    from renderer.pooling_kernels import shrink_into

    W, H = 13, 9
    rng = np.random.default_rng(4)
    for pixels in (np.arange(W * H), rng.permutation(W * H)[:50]):
        n = pixels.size
        box = BoxSums(pixels, W, H)
        num = rng.random(n) * (rng.random(n) < 0.7)
        den = rng.random(n) * 3.0 * (rng.random(n) < 0.8)
        tables = (box.table(num), box.table(den))
        for k in (1, 3, 5, 19):  # (19: wider than the image)
            num_w, den_w = box.at(tables[0], k), box.at(tables[1], k)
            for borrowed in (False, True):
                lent_w, up, lent_p = ((rng.random(n), rng.random(n), rng.random(n)) if borrowed
                                      else (np.zeros(1), np.zeros(1), np.zeros(1)))
                img, k_img, k_pix = 0.37, 1.9, 0.6
                want_prior = ratio(num_w + k_img * img + lent_w * up, den_w + k_img + lent_w)
                kk = k_pix + lent_p
                want = ratio(num + kk * want_prior, den + kk)
                out, prior = np.empty(n), np.empty(n)
                shrink_into(num, den, tables[0], tables[1], box.y, box.x, box.in_order, k, img, k_img,
                            lent_w, up, k_pix, lent_p, out, prior)
                np.testing.assert_array_equal(prior, np.broadcast_to(want_prior, (n,)))
                np.testing.assert_array_equal(out, np.broadcast_to(want, (n,)))


def test_dense_class_ids_are_np_unique_inverse():
    """pooling_kernels.dense_ids (class_pooled_v0's relabelling) gives np.unique's inverse and
    count, PLAIN_CLASS (the int64 minimum) among the values or not, and declines (-1) a range
    wider than asked, where the caller falls back to np.unique."""
    from renderer.pilot import PLAIN_CLASS
    from renderer.pooling_kernels import dense_ids

    rng = np.random.default_rng(7)
    top = np.iinfo(np.int64).max
    cases = [np.zeros(0, np.int64), np.array([5]), np.array([PLAIN_CLASS] * 3),
             np.array([PLAIN_CLASS + 1, PLAIN_CLASS])]
    for _ in range(100):
        v = rng.integers(-20, 20, rng.integers(1, 100))
        v[rng.random(v.size) < 0.2 * rng.integers(0, 2)] = PLAIN_CLASS
        cases.append(v)
    for v in cases:
        out = np.empty(v.size, np.int64)
        k = dense_ids(np.asarray(v, np.int64), 64, out)
        ids, inverse = np.unique(v, return_inverse=True)
        assert k == ids.size and np.array_equal(out, inverse.reshape(-1))
    for v in (np.array([top, PLAIN_CLASS, 0]), np.array([top, top - 100, top - 50])):
        assert dense_ids(v, 4 * v.size, np.empty(v.size, np.int64)) == -1


def test_kish_and_upper_bound_kernels_are_numpys_bytes():
    """kish_hits and own_upper_bound run one kernel pass each (accum_kernels.kish_into,
    upper_bound_into): the numpy expressions' bytes, zeros, NaN, inf and huge values included."""
    import warnings

    from renderer.accum_kernels import kish_into, upper_bound_into

    rng = np.random.default_rng(5)
    for trial in range(40):
        n = int(rng.integers(1, 500))
        count = rng.integers(0, 6, n).astype(np.int64)
        mean = rng.standard_normal(n) * 10.0 ** rng.integers(-300, 300, n) * (rng.random(n) < 0.8)
        m2 = np.abs(rng.standard_normal(n)) * 10.0 ** rng.integers(-300, 300, n) * (rng.random(n) < 0.8)
        if trial % 4 == 0:
            m2[::3], mean[::5], m2[::11], mean[1::13] = -0.0, np.nan, np.inf, -np.inf
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            c = count.astype(np.float64)
            s1, s2 = mean * c, m2 + c * mean ** 2
            kish = np.where(s2 > 0, (s1 * s1) / np.where(s2 > 0, s2, 1.0), 0.0)
            var = np.where(count > 1, m2 / np.maximum(count - 1, 1), 0.0)
            bound = np.where((count >= 2) & (mean > 0), mean + 3.0 * np.sqrt(var / np.maximum(count, 1)), np.inf)
        got = np.empty(n)
        kish_into(count, mean, m2, got)
        assert got.tobytes() == kish.tobytes()
        upper_bound_into(count, mean, m2, 3.0, got)
        assert got.tobytes() == bound.tobytes()
