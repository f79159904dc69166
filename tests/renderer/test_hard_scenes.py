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
from renderer.job import JobSettings
from renderer.local import render_to_tolerance
from renderer.rates import RateSettings
from renderer.scene import SceneError, load_scene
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


def test_case02_tiny_bright_light_caps_and_spread():
    scene = tiny_light_box(12)
    trace = TraceSettings(max_depth=6, nee=False)
    rates, budget = RateSettings(), BudgetSettings(n_max=4096)
    # a rare-event scene needs a bigger pilot than the default 6 x (2, 2): with that one the
    # pilot mostly misses the light and the median predicted / measured is 0.08 (measured);
    # with 8 x (3, 2, 2) it is ~1
    job = JobSettings(tolerance=Tolerance(mode="pixel_relative", value=0.1), rates=rates, budget=budget,
                      pilot_spp=8, pilot_rates=(3, 2, 2))
    n = scene.camera.width * scene.camera.height
    achieved, preds = [], []
    for seed in range(3):
        res = render_to_tolerance(scene, job, seed=seed, trace=trace)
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
        achieved.append(res.out.stderr_measured.ravel())
        preds.append(plan)
    # predicted vs measured variance of one camera sample, over an independent long render
    plan = preds[0]
    px = np.arange(n, dtype=np.int64)
    long = render_task(scene, px, np.zeros(n, np.int64), np.full(n, 4096, np.int64), plan.rates, 777,
                       settings=trace)
    meas = long.sums.variance()
    live = meas > 0
    ratio = plan.var_sample[live] / meas[live]
    q25, med, q75 = np.percentile(ratio, [25, 50, 75])
    print(f"tiny light, pure PT: predicted / measured Var[F] quartiles {q25:.2f} {med:.2f} {q75:.2f}; "
          f"pixels at n_max: {[p.n_at_max for p in preds]}")
    # rare events: the pilot misses the light in some pixels and catches it in others; the
    # pooling keeps the typical pixel within a factor 3, but the spread is wide (measured:
    # quartiles 0.18, 1.03, 2.79 with an 8-sample pilot): this bound guards against worse
    assert 1 / 3 < med < 3, med
    assert q75 / q25 < 30, (q25, q75)
    # across seeds the measured error of the pixels is stable (not one lucky seed)
    spread = np.std([np.median(a) for a in achieved]) / np.mean([np.median(a) for a in achieved])
    assert spread < 0.5, spread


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
