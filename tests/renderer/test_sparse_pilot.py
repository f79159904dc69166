"""The sparse first pilot round (renderer.sparse_pilot): which samples it takes, how its blocks
pool them, when it is completed to the plain pilot, and that a job planned on it is calibrated
and unbiased."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from conftest import example_scene
from renderer import sparse_pilot as sp
from renderer.accum import PilotSums, SampleSums
from renderer.budget import Tolerance
from renderer.job import JobSettings, check, final_tasks, schedule, summary
from renderer.pilot_rounds import after_sparse, exact_pilot, more_pilot, pilot_tasks
from renderer.local import render_to_tolerance
from renderer.tasks import merge_rendered, merge_results, run_tasks, uniform_tasks


def relmse_job(value: float, **kw) -> JobSettings:
    return JobSettings(tolerance=Tolerance(mode="image_relmse", value=value), **kw)


def counts_of(tasks, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(start, count) per pixel over the tasks (each pixel in at most one task)."""
    start, count = np.zeros(n, np.int64), np.zeros(n, np.int64)
    for t in tasks:
        assert (count[t.pixels] == 0).all()
        start[t.pixels], count[t.pixels] = t.sample_start, t.sample_count
    return start, count


@pytest.mark.parametrize("W,H", [(64, 64), (65, 67)])
def test_the_sparse_round_takes_sample_0_of_one_checkerboard_colour(W, H):
    job = relmse_job(1e-3)
    tasks = pilot_tasks(W, H, job)
    start, count = counts_of(tasks, W * H)
    y, x = np.divmod(np.arange(W * H), W)
    assert np.array_equal(count, ((x + y) % 2 == 0).astype(np.int64))
    assert (start == 0).all() and all(t.pilot and t.rates.shape == (t.pixels.size, 2) for t in tasks)
    # one task per 2 x 2 tiles of the plain pilot: as many samples per task as its 2-sample tiles
    big = sp.BLOCK * job.tile
    assert len(tasks) == -(-W // big) * -(-H // big)


@pytest.mark.parametrize("W,H,b", [(64, 64, 2), (511, 600, 2), (512, 512, 4), (1100, 1024, 8), (4096, 2048, 16)])
def test_a_large_image_takes_larger_blocks_with_two_samples_each(W, H, b):
    """Blocks keep GRID_SIDE (128) of them a side; each block's top-left pixel and the one half a
    block down and right take sample 0, and a task holds b x b pilot tiles (2 samples per block)."""
    assert sp.block_size(W, H) == b and sp.grid(W, H) == (-(-W // b), -(-H // b))
    if W * H > 2_000_000:
        return
    job = relmse_job(1e-3)
    start, count = counts_of(pilot_tasks(W, H, job), W * H)
    y, x = np.divmod(np.arange(W * H), W)
    i, j = x % b, y % b
    assert np.array_equal(count, ((i == j) & (i % (b // 2) == 0)).astype(np.int64))
    full = (x < W - W % b) & (y < H - H % b)  # whole blocks: exactly two samples each
    per_block = np.bincount(sp.block_of(W, H)[full], weights=count[full])
    assert set(per_block[per_block > 0].tolist()) == {2.0}

def test_the_plain_pilot_where_the_sparse_round_does_not_apply():
    for job, size in ((relmse_job(1e-3), sp.MIN_SIDE - 1),
                      (relmse_job(1e-3, sparse_pilot=False), 64),
                      (JobSettings(tolerance=Tolerance(mode="pixel_relative", value=0.05)), 64),
                      (relmse_job(1e-3, **exact_pilot(6)), 64)):
        _, count = counts_of(pilot_tasks(size, size, job), size * size)
        assert (count == min(job.two_round_start_spp, job.pilot_spp)).all() or (count == job.pilot_spp).all()


def sums_of(samples: list[np.ndarray], rays: list[np.ndarray]) -> SampleSums:
    """SampleSums of per-pixel camera samples ((k_p, 3) RGB, sample index = row) and rays (k_p,)."""
    n = len(samples)
    s = SampleSums.zeros(n)
    for p, (f, r) in enumerate(zip(samples, rays)):
        if not len(f):
            continue
        g = f.mean(axis=1)
        odd = np.arange(len(f)) % 2 == 1
        s.count[p], s.sum_rgb[p], s.sum2_rgb[p] = len(f), f.sum(0), (f ** 2).sum(0)
        s.mean[p], s.m2[p], s.rays[p] = g.mean(), ((g - g.mean()) ** 2).sum(), r.sum()
        s.odd_count[p], s.odd_sum_rgb[p], s.odd_sum2_rgb[p] = odd.sum(), f[odd].sum(0), (f[odd] ** 2).sum(0)
    return s


@pytest.mark.parametrize("W,H,b", [(6, 4, 2), (5, 7, 2), (9, 10, 4)])
def test_a_block_pools_its_pixels_samples(W, H, b, monkeypatch):
    """to_blocks equals the sums of each block's samples taken together (odd sizes: edge blocks of
    one or two pixels), the tree's sums added."""
    monkeypatch.setattr(sp, "block_size", lambda w, h: b)
    rng = np.random.default_rng(3)
    k = rng.integers(0, 4, W * H)
    f = [rng.lognormal(size=(int(c), 3)) for c in k]
    r = [rng.integers(1, 9, int(c)) for c in k]
    tree = PilotSums.zeros(W * H, 2)
    tree.s2_sum[:] = rng.random(tree.s2_sum.shape)
    tree.n_int[:] = rng.integers(0, 5, tree.n_int.shape)
    blocks, btree = sp.to_blocks(sums_of(f, r), tree, W, H)
    owner = sp.block_of(W, H)
    nb = int(np.prod(sp.grid(W, H)))
    # a block's samples in pixel order: the odd / even halves follow each pixel's own sample index
    want = SampleSums.zeros(nb)
    for b in range(nb):
        px = np.flatnonzero(owner == b)
        one = sums_of([np.concatenate([f[p] for p in px]).reshape(-1, 3)], [np.concatenate([r[p] for p in px])])
        for name in ("count", "sum_rgb", "sum2_rgb", "mean", "m2", "rays"):
            getattr(want, name)[b] = getattr(one, name)[0]
        want.odd_count[b] = sum(int((np.arange(len(f[p])) % 2 == 1).sum()) for p in px)
        want.odd_sum_rgb[b] = sum(f[p][1::2].sum(0) for p in px)
    for name in ("count", "rays", "odd_count"):
        assert np.array_equal(getattr(blocks, name), getattr(want, name)), name
        assert getattr(blocks, name).dtype == np.int64
    for name in ("sum_rgb", "sum2_rgb", "mean", "m2", "odd_sum_rgb"):
        np.testing.assert_allclose(getattr(blocks, name), getattr(want, name), rtol=1e-12, atol=1e-12, err_msg=name)
    assert np.array_equal(btree.n_int, np.stack([tree.n_int[owner == b].sum(0) for b in range(nb)]))
    np.testing.assert_allclose(btree.s2_sum, np.stack([tree.s2_sum[owner == b].sum(0) for b in range(nb)]))


@pytest.mark.parametrize("W,H", [(64, 64), (65, 97), (511, 600), (512, 512), (1100, 1030)])
def test_the_sampled_pixels_and_their_blocks_without_a_pass_over_the_image(W, H):
    """sampled_pixels lists, in order, the pixels of the rule (in each b x b block the top-left
    one and the one half a block down and right) picked from the whole image; and to_blocks
    from those pixels alone gives the bytes of to_blocks over every pixel, on a sparse round's
    merged sums; block_of of given pixels is block_of of every pixel at them."""
    n = W * H
    b = sp.block_size(W, H)
    y, x = np.divmod(np.arange(n, dtype=np.int64), W)
    i, j = x % b, y % b
    picked = np.flatnonzero((i == j) & (i % max(b // 2, 1) == 0))
    assert np.array_equal(sp.block_of(W, H, picked), sp.block_of(W, H)[picked])
    assert np.array_equal(sp.sampled_pixels(W, H), picked)
    rng = np.random.default_rng(5)
    s, tree = SampleSums.zeros(n), PilotSums.zeros(n, 2)
    m = picked.size
    s.count[picked] = 1
    s.mean[picked], s.rays[picked] = rng.lognormal(size=m), rng.integers(1, 9, m)
    s.sum_rgb[picked] = s.sum2_rgb[picked] = rng.lognormal(size=(m, 3))
    tree.s2_sum[picked], tree.n_int[picked] = rng.random((m, 3)), rng.integers(0, 5, (m, 3))
    whole = sp.to_blocks(s, tree, W, H)
    few = sp.to_blocks(s, tree, W, H, pixels=sp.sampled_pixels(W, H))
    for a, b in zip(whole, few):
        for f in dataclasses.fields(a):
            assert getattr(a, f.name).tobytes() == getattr(b, f.name).tobytes(), f.name


def test_the_block_pooling_kernel_gives_the_numpy_passes_bytes():
    """to_blocks' kernels against the numpy passes they replaced (bincount-free: zeros, then each
    pixel's row added in order), on random sums of every pixel."""
    W, H = 70, 66
    n = W * H
    rng = np.random.default_rng(9)
    s = SampleSums.zeros(n)
    s.count[:] = rng.integers(0, 5, n)
    s.mean[:], s.m2[:], s.rays[:] = rng.lognormal(size=n), rng.exponential(size=n), rng.integers(0, 20, n)
    s.sum_rgb[:] = rng.lognormal(size=(n, 3))
    owner = sp.block_of(W, H)
    nb = int(np.prod(sp.grid(W, H)))

    def add(values):
        out = np.zeros((nb,) + values.shape[1:], values.dtype)
        for i in range(n):
            out[owner[i]] += values[i]
        return out

    count = add(s.count)
    c = s.count.astype(np.float64)
    mean = add(c * s.mean) / np.maximum(count, 1)
    m2 = add(s.m2 + c * (s.mean - mean[owner]) ** 2)
    blocks, _ = sp.to_blocks(s, None, W, H)
    for name, want in (("count", count), ("mean", mean), ("m2", m2), ("rays", add(s.rays)),
                       ("sum_rgb", add(s.sum_rgb))):
        assert getattr(blocks, name).tobytes() == want.tobytes(), name


def test_the_completed_sparse_round_is_the_plain_pilot():
    """Where the final stage dwarfs the sparse round, more_pilot completes it: samples count_p ..
    of every pixel, up to the plain pilot's first round; merged, the same numbers as that pilot
    (each sample a pure function of its pixel and index; only the merge order differs)."""
    W = H = 64
    scene = example_scene("cornell", W)
    job = relmse_job(2e-4)
    levels = len(job.pilot_rates)
    tasks = pilot_tasks(W, H, job)
    sums, tree = merge_results(W * H, tasks, run_tasks(scene, tasks, 5), levels=levels)
    assert sp.is_sparse(sums, W * H)
    more = more_pilot(sums, W, H, job)
    start, count = counts_of(more, W * H)
    assert np.array_equal(start, sums.count) and ((start + count) == job.two_round_start_spp).all()
    sums, tree = merge_results(W * H, more, run_tasks(scene, more, 5), levels=levels, into=(sums, tree))
    plain_job = relmse_job(2e-4, sparse_pilot=False)
    plain = pilot_tasks(W, H, plain_job)
    psums, ptree = merge_results(W * H, plain, run_tasks(scene, plain, 5), levels=levels)
    assert not sp.is_sparse(sums, W * H)
    for name in ("count", "rays", "odd_count"):
        assert np.array_equal(getattr(sums, name), getattr(psums, name)), name
    for name in ("sum_rgb", "sum2_rgb", "mean", "m2"):
        np.testing.assert_allclose(getattr(sums, name), getattr(psums, name), rtol=1e-9, atol=1e-12, err_msg=name)
    for name in ("n_int", "n_par", "rays"):
        assert np.array_equal(getattr(tree, name), getattr(ptree, name)), name
    np.testing.assert_allclose(tree.s2_sum, ptree.s2_sum, rtol=1e-9, atol=1e-12)
    # ... and the job goes on as a plain pilot's (the cost rule may double it to pilot_spp)
    res = render_to_tolerance(scene, job, seed=5)
    assert not res.summary["pilot"]["sparse"] and res.summary["pilot"]["spp"] >= job.two_round_start_spp
    assert res.summary["pilot"]["rounds"] >= 2


def test_the_sparse_round_is_kept_where_the_final_stage_is_small_and_completed_where_it_lacks_hits():
    W = H = 64
    scene = example_scene("mountain_low", W)
    job = relmse_job(2e-3)
    tasks = pilot_tasks(W, H, job)
    sums, tree = merge_results(W * H, tasks, run_tasks(scene, tasks, 5), levels=len(job.pilot_rates))
    assert after_sparse(sums, W, H, job) == []
    assert after_sparse(sums, W, H, dataclasses.replace(job, sparse_cost_ratio=1e-3))
    assert after_sparse(sums, W, H, dataclasses.replace(job, pilot_hits=1e9))
    # the schedule of the sparse round: the blocks' plan on their pixels, finite, constant per block
    sched = schedule(sums, tree, W, H, job)
    owner = sp.block_of(W, H)
    p = sched.plan
    assert p.N.shape == (W * H,) and p.rates.shape[0] == W * H and sched.I.shape == (W * H,)
    for a in (p.N, p.rates, p.var_pixel, p.cost_sample, sched.I):
        assert np.all(np.isfinite(a))
        first = np.zeros((owner.max() + 1,) + a.shape[1:], a.dtype)
        first[owner] = a
        assert np.array_equal(a, first[owner])
    assert p.total_rays == pytest.approx(float(np.sum(p.N * p.cost_sample)))


@pytest.mark.parametrize("W,H", [(64, 64), (65, 67), (300, 129), (512, 700), (1100, 2049), (63, 200)])
def test_the_sparse_rounds_task_count_without_cutting_it(W, H):
    """sparse_round_tasks (how the farm knows its pilot results are the sparse round alone) is
    the number of tasks pilot_tasks cuts the round into; 0 where the pilot does not start with it."""
    from renderer.pilot_rounds import sparse_round_tasks

    job = relmse_job(0.01)
    expected = len(pilot_tasks(W, H, job)) if sp.applies(W, H) else 0
    assert sparse_round_tasks(W, H, job) == expected
    assert sparse_round_tasks(W, H, relmse_job(0.01, sparse_pilot=False)) == 0


@pytest.mark.parametrize("name,W,H,target", [("mountain_low", 64, 64, 2e-3), ("cornell", 67, 65, 2e-4)])
def test_compact_sums_of_the_sparse_round_give_the_image_order_bytes(name, W, H, target):
    """The local render merges the sparse round into sums of its sampled pixels alone
    (is_compact); the farm merges it in image order. Both give the same bytes: the completion
    tasks (after_sparse, or [] where the block plan is kept), the plan, the check's verdict on
    the same final samples and the summary; expanded to image order, the compact sums are the
    image-order ones."""
    from conftest import example_doc
    from renderer.geometry import compile_scene
    from renderer.scene import load_scene

    doc = example_doc(name)
    doc["camera"]["width"], doc["camera"]["height"] = W, H  # odd sizes: edge blocks of fewer pixels
    scene = compile_scene(load_scene(doc))
    job = relmse_job(target)
    n = W * H
    tasks = pilot_tasks(W, H, job)
    levels = len(job.pilot_rates)
    whole = merge_results(n, tasks, run_tasks(scene, tasks, 3), levels=levels)
    pixels = sp.sampled_pixels(W, H)
    few = merge_rendered(scene, tasks, 3, n, levels=levels, rows=pixels)
    assert sp.is_compact(few[0], n) and not sp.is_compact(whole[0], n)
    assert sp.is_sparse(few[0], n) and sp.is_sparse(whole[0], n)
    for a, b in zip(sp.expand(*few, pixels, n), whole):
        for f in dataclasses.fields(a):
            assert getattr(a, f.name).tobytes() == getattr(b, f.name).tobytes(), f.name
    more_a, more_b = after_sparse(few[0], W, H, job), after_sparse(whole[0], W, H, job)
    assert len(more_a) == len(more_b) and (name == "cornell") == bool(more_a)
    for a, b in zip(more_a, more_b):
        assert all(np.array_equal(getattr(a, k), getattr(b, k)) for k in ("pixels", "sample_start", "sample_count"))
    sa, sb = schedule(*few, W, H, job), schedule(*whole, W, H, job)
    for f in dataclasses.fields(sa.plan):
        x, y = getattr(sa.plan, f.name), getattr(sb.plan, f.name)
        assert (x.tobytes() == y.tobytes()) if isinstance(x, np.ndarray) else x == y, f.name
    assert sa.I.tobytes() == sb.I.tobytes()
    ftasks = final_tasks(sa.plan, W, H, job)
    fsums, _ = merge_rendered(scene, ftasks, 3, n)
    va = check(fsums, few[0], sa.plan, sa.I, job, W, H)
    vb = check(fsums, whole[0], sb.plan, sb.I, job, W, H)
    assert va.extra.tobytes() == vb.extra.tobytes() and va.summary() == vb.summary()
    assert summary(sa, few[0], fsums, {}, va) == summary(sb, whole[0], fsums, {}, vb)
    with pytest.raises(ValueError, match="not all rows"):
        sp.compact_rows(pixels, np.array([pixels[0] + 1]))


@pytest.fixture(scope="module")
def mountain_reference():
    """The low mountain at 64^2, 2048 uniform samples per pixel (independent seed)."""
    scene = example_scene("mountain_low", 64)
    tasks = uniform_tasks(64, 64, 2048)
    sums, _ = merge_results(64 * 64, tasks, run_tasks(scene, tasks, seed=999))
    return scene, sums


def test_a_job_planned_on_the_sparse_round_is_calibrated_and_unbiased(mountain_reference):
    """image_relmse on the low mountain at 64^2, where the sparse round's block plan is kept:
    achieved relMSE within 30% of the target on average over seeds (issue 3), and the seeds'
    mean image agrees with the reference (z-test over the image sum)."""
    scene, reference = mountain_reference
    ref = reference.image()
    var_ref = np.repeat((reference.variance() / reference.count)[:, None], 3, 1)
    ref_noise = float(np.mean(var_ref / (ref ** 2 + 1e-2)))
    target = 2e-3
    job = relmse_job(target)
    achieved, images = [], []
    for seed in range(12):
        res = render_to_tolerance(scene, job, seed=seed)
        assert res.summary["pilot"]["sparse"] and res.summary["pilot"]["rounds"] == 1
        img = res.out.image.reshape(-1, 3)
        assert np.all(np.isfinite(img)) and np.all(np.isfinite(res.out.stderr_predicted))
        achieved.append(float(np.mean((img - ref) ** 2 / (ref ** 2 + 1e-2))) - ref_noise)
        images.append(img.mean(axis=1))
    ratio = np.mean(achieved) / target
    print(f"sparse-round image_relmse achieved / requested {ratio:.3f}")
    assert 0.7 < ratio < 1.3, achieved
    mean = np.mean(images, axis=0)
    var_mean = np.var(images, axis=0, ddof=1) / len(images)
    z = (mean - ref.mean(axis=1)).sum() / np.sqrt((var_mean + reference.variance() / reference.count).sum())
    assert abs(z) < 4.0, z


def test_hard_cases_on_the_sparse_round_complete_it_and_stay_finite():
    """Hard cases 1 and 2 at 64^2 under image_relmse, where the sparse round is tried first: a
    black image (every pilot sample 0, no hits at all) and the tiny bright light under pure path
    tracing (a rare event) both have too few hits, so the round is completed and the pilot grows
    as a plain one does, but for the black image's scene, where nothing emits, whose plan is made
    on the sparse round's blocks (since session 35: no round can find a hit there); nothing
    non-finite reaches the rates, N or the image."""
    from test_hard_scenes import tiny_light_box

    from conftest import example_doc
    from renderer.geometry import compile_scene
    from renderer.scene import load_scene
    from renderer.tracer import TraceSettings

    doc = example_doc("cornell", 64)
    doc["materials"]["light"]["emission"] = [0.0, 0.0, 0.0]
    black = compile_scene(load_scene(doc))
    for scene, trace in ((black, TraceSettings()), (tiny_light_box(64), TraceSettings(max_depth=6, nee=False))):
        job = relmse_job(0.05)
        tasks = pilot_tasks(64, 64, job)
        sums, _ = merge_results(64 * 64, tasks, run_tasks(scene, tasks, 2, trace), levels=len(job.pilot_rates))
        assert sp.is_sparse(sums, 64 * 64) and after_sparse(sums, 64, 64, job)  # too few hits: completed
        res = render_to_tolerance(scene, job, seed=2, trace=trace)
        if scene is black:
            assert after_sparse(sums, 64, 64, job, lit=False) == [] and not res.out.image.any()
            assert res.summary["pilot"]["sparse"] and res.summary["pilot"]["rounds"] == 1
        else:
            assert not res.summary["pilot"]["sparse"] and res.summary["pilot"]["spp"] > job.two_round_start_spp
        p = res.schedule.plan
        for a in (p.rates, p.var_pixel, p.cost_sample, res.out.image, res.out.stderr_predicted):
            assert np.all(np.isfinite(a))
        assert p.N.min() >= job.budget.n_min and p.N.max() <= job.budget.n_max


@pytest.mark.parametrize("n_classes, max_half", [(4, 5), (60, 1)])
def test_the_class_window_kernel_sums_each_cells_own_class_only(n_classes, max_half):
    """class_window_sums against the direct sums: every cell's (2 half + 1)^2 window, clipped at
    the grid's edges, over the cells of its own class (per-class summed-area tables on the
    classes' bounding boxes; with many scattered classes and small windows, direct window sums)."""
    from renderer.pooling_kernels import class_window_sums

    rng = np.random.default_rng(3)
    W, H, k = 13, 9, 3
    classes = rng.integers(0, n_classes, W * H)
    classes[:20] = n_classes  # a class in one corner only
    half = rng.integers(0, max_half, W * H)
    values = rng.random((W * H, k))
    out = np.empty_like(values)
    class_window_sums(values, classes.astype(np.int64), n_classes + 1, half.astype(np.int64), W, H, out)
    y, x = np.divmod(np.arange(W * H), W)
    for q in range(W * H):
        near = (np.abs(y - y[q]) <= half[q]) & (np.abs(x - x[q]) <= half[q]) & (classes == classes[q])
        assert np.allclose(out[q], values[near].sum(axis=0), rtol=1e-12, atol=1e-12)


def test_block_classes_follow_the_low_mountains_geometry():
    """One camera ray through each block corner: the sky's blocks are class 0, the mountain's and
    the ground's interiors their material's class, the silhouette and the mountain's foot edge
    classes (negative), told apart by the materials they join; the same bytes every call."""
    W = H = 64
    scene = example_scene("mountain_low", W)
    cls = sp.corner_classes(scene, W, H)
    cols, rows = sp.grid(W, H)
    assert cls.shape == (cols * rows,) and cls.dtype == np.int64
    assert np.array_equal(cls, sp.corner_classes(scene, W, H))
    grid = cls.reshape(rows, cols)
    assert grid[0, 0] == 0 and grid[-1, cols // 2] > 0  # sky at the top left, ground at the bottom
    surfaces = set(np.unique(cls[cls > 0]).tolist())
    edges = set(np.unique(cls[cls < 0]).tolist())
    assert len(surfaces) == 2 and len(edges) >= 2  # mountain and ground; sky-mountain and mountain-ground
    # every column crossing from the sky to the ground passes an edge block
    for c in range(cols):
        column = grid[:, c]
        first_hit = np.flatnonzero(column != 0)[0]
        assert column[first_hit] < 0


def test_v0_pooled_by_class_does_not_cross_into_another_class():
    """level_stats with classes: a cell's V_0 rests on its class's cells only (a bright, noisy
    class beside a flat one leaves the flat one's V_0 as pooled over itself); a class whose
    windows hold no camera-sample variance (one sample a cell) keeps the plain estimate, finite."""
    from renderer.pilot import level_stats

    W = H = 9  # a 17 x 17 window (PilotSettings.class_window) covers the grid from every cell
    n = W * H
    rng = np.random.default_rng(5)
    y, x = np.divmod(np.arange(n), W)
    loud = x >= 5
    samples = SampleSums.zeros(n)
    samples.count[:] = 2
    samples.mean[:] = np.where(loud, 1.0, 0.5)
    samples.m2[:] = np.where(loud, 1.0, 1e-3) * rng.chisquare(1, n)
    tree = PilotSums.zeros(n, 2)
    tree.n_par[:, 0] = 2
    tree.n_int[:, 1] = 2
    tree.n_par[:, 1] = 2
    tree.s2_sum[:, 1] = 1e-4 * 2
    tree.rays[:, 0] = 2
    tree.rays[:, 1] = 4
    classes = np.where(loud, 2, 1).astype(np.int64)
    st = level_stats(samples, tree, np.array([2.0, 2.0]), W, H, np.arange(n), classes=classes)
    quiet = ~loud
    m2, den = samples.m2[quiet].sum(), float(quiet.sum())
    # the quiet class's pooled S_0 less p_1 S_1 / m_1, over its own cells alone
    p1 = st.p[quiet, 0]
    expect = np.maximum(m2 / den - p1 * 1e-4 / 2.0, 0.1 * m2 / den)
    assert np.allclose(st.V0[quiet], expect, rtol=1e-9)
    assert st.V0[loud].min() > 10 * st.V0[quiet].max()
    one = dataclasses.replace(samples, count=np.ones(n, np.int64), m2=np.zeros(n))
    st1 = level_stats(one, tree, np.array([2.0, 2.0]), W, H, np.arange(n), classes=classes)
    assert np.all(np.isfinite(st1.V0)) and np.all(st1.V0 >= 0)


def test_classes_computed_meanwhile_give_the_same_plan():
    """schedule's classes as a function called once level_stats needs them (the local renderer
    computes them on its background thread meanwhile, renderer.workpool.in_background): the
    same plan bit for bit as the array; a function giving None, the plan without classes."""
    from renderer.emitter_edges import edge_moments
    from renderer.job import block_classes
    from renderer.workpool import in_background

    scene = example_scene("mountain_low", 64)
    job = JobSettings(tolerance=Tolerance(mode="image_relmse", value=1e-2))
    W = H = 64
    tasks = pilot_tasks(W, H, job)
    samples, tree = merge_rendered(scene, tasks, 3, W * H, levels=len(job.pilot_rates),
                                   rows=sp.sampled_pixels(W, H))
    edges = edge_moments(scene, 3)
    classes = block_classes(scene, samples, W, H, job)
    assert classes is not None
    plans = [schedule(samples, tree, W, H, job, edges, c).plan for c in
             (classes, in_background(block_classes, scene, samples, W, H, job).result, None, lambda: None)]
    assert np.array_equal(plans[0].N, plans[1].N) and np.array_equal(plans[0].rates, plans[1].rates)
    assert np.array_equal(plans[2].N, plans[3].N) and np.array_equal(plans[2].rates, plans[3].rates)
    assert not np.array_equal(plans[0].N, plans[2].N)  # the classes matter here


def test_block_classes_of_a_scene_with_any_number_of_materials():
    """A scene may have any number of materials: the sets of materials at an edge block's corners
    were keyed by one int64 in the base of the material count, which overflowed from ~2^15.5 on
    (corner_classes refused such scenes, and their jobs failed). The Cornell box with 50000 unused
    materials listed first (its own get the ids 50000-50003): the same classes, its surfaces'
    shifted by 50000, and the same plan and image bit for bit."""
    from conftest import example_doc
    from renderer.geometry import compile_scene
    from renderer.scene import load_scene
    from renderer.tracer import TraceSettings

    W = 64
    doc = example_doc("cornell", W)
    many = dict(doc, materials={**{f"unused{i}": {"albedo": [0.5, 0.5, 0.5]} for i in range(50_000)},
                                **doc["materials"]})
    plain, wide = (compile_scene(load_scene(d)) for d in (doc, many))
    assert int(wide.material.max()) >= 50_000
    a, b = sp.corner_classes(plain, W, W), sp.corner_classes(wide, W, W)
    assert (a < 0).any() and (a > 0).any()
    assert np.array_equal(np.where(a > 0, a + 50_000, a), b)
    job = JobSettings(tolerance=Tolerance(mode="image_relmse", value=1e-2))
    runs = [render_to_tolerance(s, job, 3, TraceSettings(max_depth=8)) for s in (plain, wide)]
    assert runs[0].summary["pilot"]["sparse"]  # the plan is made on the blocks, by class
    assert np.array_equal(runs[0].schedule.plan.N, runs[1].schedule.plan.N)
    assert np.array_equal(runs[0].out.image, runs[1].out.image)


@pytest.mark.parametrize("top", [3, 40, 40_000])
def test_edge_set_ids_are_np_uniques_over_rows(top):
    """The ids of the edge blocks' material sets, packed into one int64 a row where the ids fit
    (top 3, 40) and by np.unique's rows where they do not (40000: 40001^4 > 2^62): np.unique's
    inverse over rows either way, repeated rows and the sky (-1) among them."""
    rng = np.random.default_rng(top)
    key = np.sort(rng.integers(-1, top + 1, size=(500, 4)), axis=1)
    key[250:] = key[rng.integers(0, 250, 250)]
    want = np.unique(key, axis=0, return_inverse=True)[1].reshape(-1)
    got = sp._set_ids(key)
    assert got.dtype == np.int64 and np.array_equal(got, want)
    assert sp._set_ids(np.zeros((0, 4), np.int64)).shape == (0,)


def test_a_light_smaller_than_a_block_does_not_lend_its_v0_to_the_class_around_it():
    """many_lights' 25 lights of 0.06 x 0.06 (~1.5 px at 96^2) miss most blocks' corners: those
    blocks were classed as the ceiling, and one sample on a light lent its V_0 (~1e3 x the
    ceiling's) to the 17 x 17 blocks around it, 10x the plain plan's samples. A block an
    emitter's outline crosses keeps the plain V_0 (outline_classes: PLAIN_CLASS, in no class's
    window): the plan stays near the plain one."""
    from renderer.pilot import PLAIN_CLASS

    import copy
    import sys
    from pathlib import Path

    from renderer.emitter_edges import outline_pixels
    from renderer.geometry import compile_scene
    from renderer.scene import load_scene
    from renderer.tracer import TraceSettings

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
    from untuned_scenes import SCENES

    W = 96
    doc = copy.deepcopy(SCENES["many_lights"])
    doc["camera"]["width"] = doc["camera"]["height"] = W
    scene = compile_scene(load_scene(doc))
    cls = sp.corner_classes(scene, W, W)
    out = sp.outline_classes(cls, sp.block_of(W, W, outline_pixels(scene)))
    own = out != cls
    assert own.sum() > 25 and np.all(out[own] == PLAIN_CLASS)
    assert np.array_equal(out[~own], cls[~own])
    N = {}
    for cp in (False, True):
        job = JobSettings(tolerance=Tolerance(mode="image_relmse", value=0.101), class_pooling=cp)
        res = render_to_tolerance(scene, job, 0, TraceSettings(max_depth=8))
        assert res.summary["pilot"]["sparse"]
        N[cp] = res.schedule.plan.N.mean()
    assert N[True] < 1.5 * N[False]


def test_the_sun_disc_in_view_does_not_lend_its_v0_to_the_sky_class():
    """The sun is no geometry: the blocks its disc falls in see the sky at their corners, and one
    pilot sample on the disc lent its V_0 to 17 x 17 blocks of the sky class (mean N 1.4 without
    the classes, ~2000 with). sun_classes gives those blocks and their neighbours (the sky's,
    class 0, around the sun's projection) the plain pilot's V_0 (renderer.pilot.PLAIN_CLASS), and nothing where the
    sun is out of view (the low mountain's is behind its camera)."""
    from renderer.pilot import PLAIN_CLASS

    from renderer.geometry import compile_scene
    from renderer.scene import load_scene
    from renderer.tracer import TraceSettings

    W = 96
    sun = np.array([-0.6, 0.25, 0.45]) / np.linalg.norm([-0.6, 0.25, 0.45])
    doc = {"camera": {"position": [0, 1, 0], "look_at": (sun * 10 + [0, -2, 0]).tolist(), "up": [0, 1, 0],
                      "vfov_deg": 40, "width": W, "height": W},
           "materials": {"g": {"albedo": [0.3, 0.3, 0.3]}},
           "shapes": [{"type": "quad", "corner": [-50, 0, -50], "edge_u": [0, 0, 100], "edge_v": [100, 0, 0],
                       "material": "g"}],
           "environment": {"type": "sky", "zenith": [0.25, 0.42, 0.9], "horizon": [0.75, 0.82, 0.95],
                           "ground": [0.2, 0.18, 0.15], "sun_direction": sun.tolist(),
                           "sun_radiance": [1300.0, 1200.0, 1050.0], "sun_angular_radius_deg": 0.5},
           "max_depth": 4}
    scene = compile_scene(load_scene(doc))
    cls = sp.corner_classes(scene, W, W)
    out = sp.sun_classes(scene, cls, W, W)
    own = out != cls
    assert 9 <= own.sum() <= 40 and np.all(cls[own] == 0) and np.all(out[own] == PLAIN_CLASS)
    N = {}
    for cp in (False, True):
        job = JobSettings(tolerance=Tolerance(mode="image_relmse", value=2e-2), class_pooling=cp)
        N[cp] = render_to_tolerance(scene, job, 0, TraceSettings(max_depth=4)).schedule.plan.N.mean()
    assert N[True] < 2 * N[False]
    low = example_scene("mountain_low", 64)
    cls = sp.corner_classes(low, 64, 64)
    assert low.has_sun and np.array_equal(sp.sun_classes(low, cls, 64, 64), cls)


def test_the_sun_out_of_view_shortcut_changes_no_class(monkeypatch):
    """sun_classes skips its per-block pass where the sun is too far off the view axis for any
    block to be within reach (_sun_far_from_view): over suns all around the camera, and a narrow
    and a wide view, the classes are those of the full pass."""
    from renderer.geometry import compile_scene
    from renderer.scene import load_scene

    rng = np.random.default_rng(5)
    W, H = 96, 64
    for vfov in (20.0, 90.0):
        for _ in range(40):
            sun = rng.normal(size=3)
            sun /= np.linalg.norm(sun)
            doc = {"camera": {"position": [0, 1, 0], "look_at": [0.3, 0.8, -5], "up": [0, 1, 0],
                              "vfov_deg": vfov, "width": W, "height": H},
                   "materials": {"g": {"albedo": [0.3, 0.3, 0.3]}},
                   "shapes": [{"type": "quad", "corner": [-50, 0, -50], "edge_u": [0, 0, 100],
                               "edge_v": [100, 0, 0], "material": "g"}],
                   "environment": {"type": "sky", "zenith": [0.25, 0.42, 0.9], "horizon": [0.75, 0.82, 0.95],
                                   "ground": [0.2, 0.18, 0.15], "sun_direction": sun.tolist(),
                                   "sun_radiance": [10.0, 10.0, 10.0],
                                   "sun_angular_radius_deg": float(rng.uniform(0.3, 8.0))},
                   "max_depth": 2}
            scene = compile_scene(load_scene(doc))
            cls = np.zeros(int(np.prod(sp.grid(W, H))), np.int64)
            fast = sp.sun_classes(scene, cls, W, H)
            with monkeypatch.context() as m:
                m.setattr(sp, "_sun_far_from_view", lambda *a: False)
                full = sp.sun_classes(scene, cls, W, H)
            assert np.array_equal(fast, full)


def test_a_cell_far_louder_than_its_class_lends_it_nothing():
    """class_outlier: one cell of a quiet class with ~1e5 x its S_0 (a shape's corner inside a
    block whose corners all see the sky) keeps the plain V_0 and leaves the rest of its class as
    pooled without it; with no such cell, the class pooling's bytes are unchanged."""
    from renderer.pilot import PilotSettings, level_stats

    W = H = 9
    n = W * H
    rng = np.random.default_rng(8)
    samples = SampleSums.zeros(n)
    samples.count[:] = 2
    samples.mean[:] = 0.8
    samples.m2[:] = 1e-6 * rng.chisquare(1, n)
    tree = PilotSums.zeros(n, 1)
    tree.n_par[:, 0] = 2
    tree.rays[:, 0] = 2
    classes = np.zeros(n, np.int64)
    base = level_stats(samples, tree, np.array([2.0]), W, H, np.arange(n), classes=classes)
    off = level_stats(samples, tree, np.array([2.0]), W, H, np.arange(n), classes=classes,
                      settings=PilotSettings(class_outlier=np.inf))
    assert np.array_equal(base.V0, off.V0)  # nothing flagged: the same bytes
    loud = samples.m2.copy()
    loud[40] = 0.2
    with_loud = dataclasses.replace(samples, m2=loud)
    st = level_stats(with_loud, tree, np.array([2.0]), W, H, np.arange(n), classes=classes)
    rest = np.arange(n) != 40
    want = np.maximum(samples.m2[rest].sum() / rest.sum(), 0.0)  # S_0 over the rest (p_1 = 0: no hits)
    np.testing.assert_allclose(st.V0[rest], want, rtol=1e-9)
    assert st.V0[40] > 1e3 * want and np.isfinite(st.V0[40])  # its own, plainly pooled
    lent = level_stats(with_loud, tree, np.array([2.0]), W, H, np.arange(n), classes=classes,
                       settings=PilotSettings(class_outlier=np.inf))
    assert lent.V0[rest].min() > 100 * want  # what it lent the class without the rule


def test_the_low_mountains_sky_blocks_keep_the_skys_v0():
    """The low mountain at 128^2: its ground's far corner pokes into a block whose four corners
    see the sky; that block alone had lent the sky blocks around it V_0 ~2e-3 (the sky's own
    ~1e-6) and the plan gave ~200 of those pixels 5-12 samples where 1 does."""
    from renderer.job import block_classes
    from renderer.pilot import PLAIN_CLASS
    from renderer.tracer import TraceSettings

    scene = example_scene("mountain_low", 128)
    job = relmse_job(1e-3)
    res = render_to_tolerance(scene, job, 1, TraceSettings(max_depth=8))
    cls = block_classes(scene, res.pilot, 128, 128, job)
    sky = cls == 0
    assert sky.sum() > 1000 and not np.any(cls == PLAIN_CLASS)
    v0 = res.schedule.stats.V0
    assert np.quantile(v0[sky], 0.999) < 1e-4, np.sort(v0[sky])[-5:]
    on_sky = sky[sp.block_of(128, 128)]
    assert np.mean(res.schedule.plan.N[on_sky] == 1) > 0.99, np.bincount(res.schedule.plan.N[on_sky])
