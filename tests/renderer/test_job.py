"""Rendering to a tolerance, end to end in-process: calibration and unbiasedness on a small scene."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from conftest import example_scene
from renderer.budget import Tolerance
from renderer.job import JobSettings, final_samples, final_tasks
from renderer.local import render_to_tolerance
from renderer.tasks import merge_results, run_tasks, uniform_tasks



def small_cornell(size: int = 32):
    return example_scene("cornell", size)


@pytest.fixture(scope="module")
def scene():
    return small_cornell()


@pytest.fixture(scope="module")
def reference(scene):
    """A 4096-spp uniform render of the same small image (independent seed)."""
    W, H = scene.camera.width, scene.camera.height
    tasks = uniform_tasks(W, H, 4096)
    sums, _ = merge_results(W * H, tasks, run_tasks(scene, tasks, seed=999))
    return sums


def relmse(img, ref):
    return float(np.mean((img - ref) ** 2 / (ref ** 2 + 1e-2)))


def test_image_relmse_is_honoured_and_unbiased(scene, reference):
    ref = reference.image()
    ref_noise = float(np.mean(np.repeat((reference.variance() / reference.count)[:, None], 3, 1)
                              / (ref ** 2 + 1e-2)))
    target = 4e-3
    job = JobSettings(tolerance=Tolerance(mode="image_relmse", value=target))
    achieved, images = [], []
    for seed in range(4):
        res = render_to_tolerance(scene, job, seed=seed)
        img = res.out.image.reshape(-1, 3)
        for name in ("image", "stderr_predicted"):
            assert np.all(np.isfinite(getattr(res.out, name)))
        achieved.append(relmse(img, ref) - ref_noise)
        images.append(img)
        assert res.summary["final"]["camera_samples"] == int(res.out.samples.sum())
    ratio = np.mean(achieved) / target
    print(f"image_relmse achieved / requested {ratio:.3f}")
    assert 0.7 < ratio < 1.3, (achieved, target)  # issue 3: within 30% of the target
    # unbiased: the seeds' average image agrees with the reference (sum over pixels, z-test)
    mean = np.mean(images, axis=0).mean(axis=1)
    var_mean = np.var([im.mean(axis=1) for im in images], axis=0, ddof=1) / len(images)
    var_ref = reference.variance() / reference.count
    z = (mean - ref.mean(axis=1)).sum() / np.sqrt((var_mean + var_ref).sum())
    assert abs(z) < 4.0, z


def test_pixel_relative_standard_errors(scene, reference):
    """Measured error / target per pixel, squared, averages near 1 (the pixel modes' promise)."""
    ref = reference.image().mean(axis=1)
    t = 0.05
    job = JobSettings(tolerance=Tolerance(mode="pixel_relative", value=t))
    res = render_to_tolerance(scene, job, seed=5)
    img = res.out.image.reshape(-1, 3).mean(axis=1)
    target = t * np.maximum(ref, job.budget.relative_floor)
    err2 = (img - ref) ** 2 - reference.variance() / reference.count
    q = np.mean(err2 / target ** 2)
    print(f"pixel_relative mean (error / target)^2 {q:.3f}")
    assert 0.7 < q < 1.3, q


def test_pixel_absolute_in_two_rounds_is_honoured_and_unbiased(scene, reference):
    """pixel_absolute's second round scales the plan by what its first round measured
    (renderer.job.check): mean (error / target)^2 over the sized pixels within issue 3's band on
    every seed, and the seeds' average image agrees with the reference (z-test)."""
    from renderer.job import two_rounds
    ref = reference.image().mean(axis=1)
    var_ref = reference.variance() / reference.count
    t = 0.02
    job = JobSettings(tolerance=Tolerance(mode="pixel_absolute", value=t))
    images = []
    for seed in range(4):
        res = render_to_tolerance(scene, job, seed=seed)
        assert two_rounds(res.schedule.plan, job)
        img = res.out.image.reshape(-1, 3).mean(axis=1)
        sized = res.schedule.plan.N > job.budget.n_min
        q = float(np.mean(((img - ref) ** 2 - var_ref)[sized]) / t ** 2)
        assert 0.7 < q < 1.3, (seed, q)
        assert np.all(res.out.samples.ravel() >= res.verdict.first)
        images.append(img)
    mean = np.mean(images, axis=0)
    var_mean = np.var(images, axis=0, ddof=1) / len(images)
    z = (mean - ref).sum() / np.sqrt((var_mean + var_ref).sum())
    assert abs(z) < 4.0, z


def test_final_tasks_balance_predicted_cost(scene):
    W, H = scene.camera.width, scene.camera.height
    job = JobSettings(tolerance=Tolerance(mode="image_relmse", value=1e-3), task_rays=2e5, min_tasks=1)
    res = render_to_tolerance(scene, job, seed=1)
    plan = res.schedule.plan
    N = final_samples(plan, job)  # the first of two rounds (renderer.reallocate)
    assert (N <= plan.N).all() and 0.4 * plan.N.sum() < N.sum() < 0.6 * plan.N.sum()
    stage_rays = float(np.sum(N * plan.cost_sample))
    for settings, size in ((job, job.task_rays),  # tasks of task_rays predicted rays
                           # a small job: cut into min_tasks tasks instead
                           (dataclasses.replace(job, min_tasks=64, min_task_rays=0.0), stage_rays / 64)):
        assert size <= job.task_rays
        # without the tail split: every task but the last near `size`
        tasks = final_tasks(plan, W, H, dataclasses.replace(settings, split_tail=False))
        costs = np.array([(t.sample_count * plan.cost_sample[t.pixels]).sum() for t in tasks])
        assert costs[:-1].min() > 0.5 * size and costs.max() < 1.5 * size + plan.cost_sample.max()
        # with it (the default): the last task's worth in three, of ~1/2, 1/4, 1/4 its size,
        # handed out last; the others as they were
        split = final_tasks(plan, W, H, settings)
        c = np.array([(t.sample_count * plan.cost_sample[t.pixels]).sum() for t in split])
        assert len(split) == len(tasks) + 2 and np.all(np.diff(c) <= 0)
        assert np.allclose(np.sort(c[:-3]), np.sort(costs)[1:], rtol=0.05)
        tail = c[-3:].sum()
        piece = max(float((t.sample_count * plan.cost_sample[t.pixels]).max()) for t in split)
        assert 0.5 * size < tail < 1.5 * size + plan.cost_sample.max()
        # (a pixel's samples go in pieces of up to `size` rays, each in the task its start is in)
        assert np.allclose(c[-3:] / tail, [0.5, 0.25, 0.25], atol=0.02 + piece / tail)
        tasks = split
        costs = c
        # numbered in the order they are handed out, longest first, so that they merge as they come
        assert np.all(np.diff(costs) <= 0)
        # every pixel's N is covered exactly once by the sample ranges
        got = np.zeros(W * H, np.int64)
        for t in tasks:
            np.add.at(got, t.pixels, t.sample_count)
        assert np.array_equal(got, N)
    assert 56 <= len(tasks) <= 72
    # ... but not into tasks below min_task_rays, whose own overhead they would not repay
    floor = dataclasses.replace(job, min_tasks=64, min_task_rays=stage_rays / 8)
    assert 7 <= len(final_tasks(plan, W, H, dataclasses.replace(floor, split_tail=False))) <= 9
    assert 9 <= len(final_tasks(plan, W, H, floor)) <= 11  # the last in three (split_tail)
    # the tasks share the stage evenly: 1.25 tasks' worth is two halves, not a task and a quarter
    # (which left one core idle for most of a small top-up)
    two = final_tasks(plan, W, H, dataclasses.replace(job, task_rays=stage_rays / 1.25, min_tasks=1,
                                                       min_task_rays=0.0, split_tail=False))
    costs = np.array([(t.sample_count * plan.cost_sample[t.pixels]).sum() for t in two])
    assert len(two) == 2 and costs.min() > 0.4 * stage_rays, costs / stage_rays


def test_the_outputs_kernel_gives_the_numpy_expressions_bytes():
    """accum_kernels.outputs_into (assemble's one pass) against the numpy expressions it
    replaces: SampleSums.image, the measured standard error from SampleSums.variance, and
    predicted_stderr, to the bit, over pixels with 0, 1 and many samples."""
    from renderer.accum import SampleSums
    from renderer.accum_kernels import outputs_into
    from renderer.job import predicted_stderr

    rng = np.random.default_rng(2)
    n = 1000
    s = SampleSums.zeros(n)
    s.count[:] = rng.integers(0, 40, n) * (rng.random(n) > 0.2)
    s.count[:10] = 1
    s.sum_rgb[:] = rng.lognormal(0.0, 1.0, (n, 3)) * s.count[:, None]
    s.m2[:] = rng.lognormal(0.0, 2.0, n) * (s.count > 1)
    var_pixel, N = rng.lognormal(-3.0, 1.0, n), rng.integers(1, 50, n)
    image, meas, pred = np.empty((n, 3)), np.empty(n), np.empty(n)
    outputs_into(s.sum_rgb, s.count, s.m2, var_pixel, N, image, meas, pred)
    assert np.array_equal(image, s.image())
    assert np.array_equal(meas, np.sqrt(s.variance() / np.maximum(s.count, 1)))
    assert np.array_equal(pred, predicted_stderr(var_pixel, N, s.count))
    assert (s.count == 0).any() and (s.count == 1).any()


def test_the_tail_split_renumbers_only_the_last_tasks_pieces():
    """_split_tail: the last task's pieces go to three tasks of 1/2, 1/4, 1/4 of it, in cut order;
    the tasks before keep their numbers; a one-task stage is split the same; none, no pieces."""
    from renderer.job import _split_tail

    task_of = np.repeat(np.arange(4), 8)
    got = _split_tail(task_of, lambda lo: np.ones(32)[lo:], 8.0)
    assert np.array_equal(got[:24], task_of[:24])
    assert np.array_equal(np.bincount(got[24:]), [0, 0, 0, 4, 2, 2])
    assert np.array_equal(_split_tail(np.zeros(8, np.int64), lambda lo: np.ones(8)[lo:], 8.0),
                          [0, 0, 0, 0, 1, 1, 2, 2])
    assert _split_tail(np.zeros(0, np.int64), lambda lo: np.zeros(0), 8.0).size == 0


@pytest.mark.parametrize("mode", ["pixel_absolute", "pixel_relative", "image_relmse"])
def test_a_job_at_the_least_tolerance_runs_to_the_cap_without_warnings(mode):
    """renderer.budget.MIN_TOLERANCE (a bad-input sweep, session 26, ran 1e-320, a subnormal whose
    square is 0, and saw "divide by zero" from the verification weights and "overflow" from the
    pilot-size estimate and the relMSE allocation; below 1e-30 it is refused since session 34):
    every stage, the verification round included, runs to n_max with no numpy warning and a
    finite image."""
    import warnings

    from renderer.budget import MIN_TOLERANCE, BudgetSettings

    scene = small_cornell(4)
    job = JobSettings(tolerance=Tolerance(mode=mode, value=MIN_TOLERANCE), budget=BudgetSettings(n_max=64))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = render_to_tolerance(scene, job, seed=3)
    assert np.all(res.out.samples >= 64) and np.all(np.isfinite(res.out.image))
