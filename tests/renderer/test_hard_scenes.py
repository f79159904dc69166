"""Hard cases of ../shared/hard-cases.md on the real tracer (the synthetic-tree versions are in
test_hard_cases.py; case 18 is in test_prediction.py).

Case 2: a tiny, very bright light under pure path tracing (the paper's setting: no light
sampling, so the light is found only by bounce rays, a rare event); case 16: the scalar the
metric uses; case 17: specular vertices are not in the scene model at all.
"""
from __future__ import annotations

import numpy as np
import pytest
from conftest import example_doc

from renderer.budget import BudgetSettings, Tolerance
from renderer.geometry import compile_scene
from renderer.job import JobSettings, final_tasks
from renderer.local import render_to_tolerance
from renderer.rates import RateSettings
from renderer.scene import SceneError, load_scene
from renderer.tasks import merge_results, run_tasks
from renderer.tracer import TraceSettings, render_task


def tiny_light_box(size: int, shrink: float = 0.15):
    """The Cornell box with its light shrunk to `shrink` of its side and brightened by
    1 / shrink^2 (same power): direct light now comes from a 0.07 x 0.06 square."""
    doc = example_doc("cornell", size)
    light = doc["shapes"][0]
    v = np.array(light["vertices"])
    c = v.mean(axis=0)
    light["vertices"] = (c + (v - c) * [shrink, 1.0, shrink]).tolist()
    mat = doc["materials"]["light"]
    mat["emission"] = [e / shrink ** 2 for e in mat["emission"]]
    return compile_scene(load_scene(doc))


CASE02_SEEDS = 3


@pytest.fixture(scope="module")
def case02():
    """The tiny-light box under pure path tracing, rendered to a tolerance with CASE02_SEEDS pilot
    seeds: (scene, trace, job, [LocalResult per seed])."""
    scene = tiny_light_box(12)
    trace = TraceSettings(max_depth=6, nee=False)
    # A rare event needs a pilot that sees it: 8 x (3, 2, 2) finds 1-5 light hits in the whole
    # 12^2 image (its image-wide second moment is 0.0004-0.4x the truth over 8 seeds, which no
    # pooling can repair). The default pilot, 6 x (2, 2), sees even fewer, and grows itself
    # (renderer.pilot_rounds.more_pilot) in 6 rounds to its cap of 128 samples, ~20-28 hits (0.15-0.2 per
    # pixel), which the hit pooling (renderer.pooling) spreads; ~0.18 M rays against 5-8 M of the
    # final stage. Tolerance 0.3: at 0.1, even the exact moments (a 2048-sample pilot, unpooled) need
    # more than n_max = 4096 samples in 64 of the 144 pixels, and the error cannot reach its target.
    job = JobSettings(tolerance=Tolerance(mode="pixel_relative", value=0.3), rates=RateSettings(),
                      budget=BudgetSettings(n_max=4096))
    return scene, trace, job, [render_to_tolerance(scene, job, seed=s, trace=trace) for s in range(CASE02_SEEDS)]


def test_case02_tiny_bright_light_caps(case02):
    _, _, job, results = case02
    rates, budget = job.rates, job.budget
    for res in results:
        plan = res.schedule.plan
        for name in ("rates", "var_sample", "var_pixel", "cost_sample", "tau"):
            assert np.all(np.isfinite(getattr(plan, name))), name
        assert np.all(np.isfinite(res.out.image)) and np.all(np.isfinite(res.out.stderr_predicted))
        # no pixel's N or rays per camera sample blow past the caps
        assert plan.N.max() <= budget.n_max and plan.N.min() >= budget.n_min
        assert plan.rates.min() >= rates.r_min and plan.rates.max() <= rates.r_max
        assert plan.cost_sample.max() <= rates.max_rays * (1 + 1e-9)
        # the clamps are reported, and the predicted error owns up to them
        if plan.n_at_max:
            assert res.summary["clamps"]["n_at_max"] == plan.n_at_max


def test_case02_tiny_bright_light_with_light_sampling_is_predicted():
    """The same light with NEE on (the default): sampled at every vertex, it is no rare event, and
    the prediction holds for every pilot seed (measured: medians 1.00-1.12 over 4 seeds)."""
    scene = tiny_light_box(12)
    trace = TraceSettings(max_depth=6, nee=True)
    job = JobSettings(tolerance=Tolerance(mode="pixel_relative", value=0.1), budget=BudgetSettings(n_max=4096))
    n = scene.camera.width * scene.camera.height
    px = np.arange(n, dtype=np.int64)
    for seed in range(3):
        plan = render_to_tolerance(scene, job, seed=seed, trace=trace).schedule.plan
        long = render_task(scene, px, np.zeros(n, np.int64), np.full(n, 2048, np.int64), plan.rates,
                           777 + seed, settings=trace)
        meas = long.sums.variance()
        live = meas > 0
        med = np.median(plan.var_sample[live] / meas[live])
        assert 0.6 < med < 1.6, (seed, med)


def test_case02_tiny_bright_light_prediction_across_seeds(case02):
    """For every pilot seed (not one lucky seed): predicted vs measured variance of one camera
    sample, the typical pixel within a factor 3 and the spread bounded; and the achieved error,
    mean (error / target)^2 within [1/3, 3].

    Both are measured with a second final render of the same plan (independent samples): a long
    render as the reference does not work here, since its own noise is ~Var[F] / its samples,
    tens of times the target at any affordable length, and a pixel whose reference saw no hit has
    a zero 'reference' and a zero estimate of its noise. Var[F] is measured from both renders'
    samples at the plan's rates (thousands per pixel); the achieved variance of the pixel mean is
    E[(a - b)^2] / 2 for two unbiased renders a, b of the same plan, against the target
    t max(I, floor) with I their mean. Measured with the default pilot grown to 128 x (2, 2) over
    7 seeds: medians 0.93-2.09, spreads 3.7-7.4, (error / target)^2 0.89-1.96 (a one-round
    128 x (3, 2, 2) pilot: 1.15-2.14 and 1.08-1.41 over 3 seeds). Without the hit pooling
    (prior_hits = pixel_hits = 0) 128 x (3, 2, 2) pilots give medians 0.13-0.29, spreads 35-53 and
    (error / target)^2 3.2-3.4 (4 seeds)."""
    scene, trace, job, results = case02
    W, H = scene.camera.width, scene.camera.height
    medians, spreads, q = [], [], []
    for k, res in enumerate(results):
        plan = res.schedule.plan
        # the default pilot saw too little and grew to its cap, where it saw the light
        assert res.schedule.pilot_rounds == 6 and res.summary["pilot"]["spp"] == job.max_pilot_spp
        assert res.schedule.stats.hits.sum() > 2 * job.pooling.prior_hits
        tasks = final_tasks(plan, W, H, job)
        other, _ = merge_results(W * H, tasks, run_tasks(scene, tasks, 1000 + k, trace))
        meas = (res.final.variance() + other.variance()) / 2
        live = meas > 0
        q25, med, q75 = np.percentile(plan.var_sample[live] / meas[live], [25, 50, 75])
        medians.append(med)
        spreads.append(q75 / max(q25, 1e-300))
        a, b = res.final.image().mean(axis=1), other.image().mean(axis=1)
        target = job.tolerance.value * np.maximum((a + b) / 2, job.budget.relative_floor)
        q.append(float(np.mean((a - b) ** 2 / 2 / target ** 2)))
    print(f"tiny light, pure PT: predicted / measured Var[F] median per seed {np.round(medians, 3)}, "
          f"spread q75/q25 {np.round(spreads, 1)}, mean (error / target)^2 per seed {np.round(q, 2)}")
    assert all(1 / 3 < m < 3 for m in medians), medians
    assert max(spreads) < 30, spreads
    assert all(1 / 3 < x < 3 for x in q), q


def test_case16_scalar_is_the_mean_of_rgb_per_camera_sample():
    """The metric's scalar: SampleSums.m2 is the spread of mean(RGB) of each camera sample
    (not luminance, not per channel), measured here against samples rendered one by one."""
    scene = tiny_light_box(8, shrink=1.0)
    pixel = np.array([27], np.int64)
    rates = np.ones((1, 2))
    one = [render_task(scene, pixel, np.array([k]), np.array([1]), rates, 5).sums for k in range(48)]
    values = np.array([s.sum_rgb[0] for s in one])  # (48, 3): each camera sample's RGB
    both = render_task(scene, pixel, np.array([0]), np.array([48]), rates, 5).sums
    np.testing.assert_allclose(both.sum_rgb[0], values.sum(axis=0), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(both.variance()[0], np.var(values.mean(axis=1), ddof=1), rtol=1e-7, atol=1e-15)


@pytest.mark.parametrize("material", [{"albedo": [1, 1, 1], "specular": True},
                                      {"albedo": [1, 1, 1], "type": "mirror"}])
def test_case17_specular_materials_are_refused(material):
    """The scene model is diffuse-only, so no delta vertex can reach the metric (a mirror would
    need rate 1 at its vertices: hard case 17); a scene asking for one is refused by name."""
    doc = example_doc("cornell")
    doc["materials"]["white"] = material
    with pytest.raises(SceneError, match="white"):
        load_scene(doc)


@pytest.mark.parametrize("mode, value", [("pixel_relative", 0.05), ("pixel_absolute", 1e13), ("image_relmse", 0.05)])
def test_a_sky_of_radiance_1e15_plans_finite_non_negative_variances(mode, value):
    """A box under a constant sky of radiance 1e15: the pooled window sums (differences of prefix
    sums) round below 0 beside such values (-4e10 against 2.5e29), and a negative V_0 made the
    plan's predicted error and the error map NaN (a numerics sweep, session 27)."""
    import warnings

    doc = {"camera": {"position": [0, 0, 3.9], "look_at": [0, 0, 0], "vfov_deg": 39.3, "width": 16, "height": 16},
           "materials": {"m": {"albedo": [0.5, 0.5, 0.5]}},
           "shapes": [{"type": "box", "min": [-0.5, -0.5, -0.5], "max": [0.5, 0.5, 0.5], "material": "m"}],
           "environment": {"type": "constant", "radiance": [1e15, 1e15, 1e15]}}
    scene = compile_scene(load_scene(doc))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = render_to_tolerance(scene, JobSettings(tolerance=Tolerance(mode=mode, value=value)), seed=1)
    plan = res.schedule.plan
    assert np.all(plan.var_sample >= 0) and np.isfinite(plan.predicted_error)
    for name in ("image", "stderr_predicted", "stderr_measured"):
        assert np.all(np.isfinite(getattr(res.out, name))), name


@pytest.mark.parametrize("mode, value", [("pixel_relative", 0.2), ("image_relmse", 0.01)])
def test_a_floor_scaled_with_the_scene_renders_the_same_job_at_any_scale(mode, value):
    """The relative modes stop being relative below an absolute floor (0.1, relMSE's eps 1e-2),
    which suits values of order 1. A scene 1024x brighter (its light in other units) with the floor
    1024x higher (BudgetSettings.with_floor) is the same job: the same plan, the same samples, its
    image exactly 1024x (a power of 2 scales every float exactly). With the default floor it plans
    more samples, its dark pixels no longer under the floor: 1.3-1.4x on this box, whose pixels are
    mostly bright (a darker room of a numerics sweep, session 27: 65x at 10x its light)."""
    k = 1024.0

    def scene(scale):
        doc = example_doc("cornell", 16)
        mat = doc["materials"]["light"]
        mat["emission"] = [e * scale for e in mat["emission"]]
        return compile_scene(load_scene(doc))

    tol = Tolerance(mode=mode, value=value)
    # with_floor(0.1): relmse_eps 0.1^2, a rounding off the default's 1e-2, as 102.4^2 is off 1e-2 * 2^20
    base = render_to_tolerance(scene(1.0), JobSettings(tolerance=tol, budget=BudgetSettings.with_floor(0.1)), seed=3)
    bright = scene(k)
    scaled = render_to_tolerance(bright, JobSettings(tolerance=tol, budget=BudgetSettings.with_floor(0.1 * k)),
                                 seed=3)
    np.testing.assert_array_equal(scaled.schedule.plan.N, base.schedule.plan.N)
    np.testing.assert_array_equal(scaled.schedule.plan.rates, base.schedule.plan.rates)
    np.testing.assert_array_equal(scaled.final.count, base.final.count)
    np.testing.assert_array_equal(scaled.out.image, base.out.image * k)
    assert scaled.summary["tolerance"] == base.summary["tolerance"]
    unfloored = render_to_tolerance(bright, JobSettings(tolerance=tol), seed=3)
    assert unfloored.schedule.plan.N.sum() > 1.2 * base.schedule.plan.N.sum()


def test_a_floor_out_of_range_is_refused_with_its_range():
    for bad in (0.0, 1e-101, 1e16, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="floor must be in"):
            BudgetSettings.with_floor(bad)
    assert BudgetSettings.with_floor(2.0).relmse_eps == 4.0
