"""The error metric on real scenes: predicted vs measured variance, and where the samples go.

issue 3, item 2: the variance of one camera sample that the plan predicts from the pilot (at the
rates it chose) against the variance measured over many independent camera samples rendered with
those rates: the median ratio over pixels within [0.8, 1.25]. Hard case 18: emitter edges get the
most camera rays. Small images keep it cheap (each scene ~10^7 rays).
"""
from __future__ import annotations


import numpy as np
import pytest

from conftest import example_scene
from renderer.budget import Tolerance
from renderer.job import JobSettings
from renderer.local import render_to_tolerance
from renderer.tracer import render_task



def measured_variance(scene, rates: np.ndarray, spp: int, seed: int) -> np.ndarray:
    """Per-pixel variance of one camera sample (scalar mean RGB) over spp independent samples."""
    n = scene.camera.width * scene.camera.height
    px = np.arange(n, dtype=np.int64)
    res = render_task(scene, px, np.zeros(n, np.int64), np.full(n, spp, np.int64), rates, seed)
    return res.sums.variance()


@pytest.mark.parametrize("name,size,spp", [("cornell", 24, 768), ("mountain_low", 32, 512)])
def test_predicted_variance_matches_measured(name, size, spp):
    """Over the jobs of four seeds (one seed's small image is a few hundred sized pixels, and its
    share within [0.4, 2.5] moved by +-3 points from seed to seed), pooled."""
    scene = example_scene(name, size)
    job = JobSettings(tolerance=Tolerance(mode="image_relmse", value=1e-3))
    ratios, all_px, live_share = [], [], []
    for seed in (3, 4, 5, 6):
        res = render_to_tolerance(scene, job, seed=seed)
        plan = res.schedule.plan
        meas = measured_variance(scene, plan.rates, spp, seed=1234 + seed)
        # the pixels whose N the prediction sets: at n_min (sky, the emitter seen directly: hard
        # case 3) the prediction only has to stay below the target, and is shrunk toward its
        # neighbours' there on purpose (a pilot that saw nothing may have missed a small object)
        live = (meas > 0) & (plan.N > job.budget.n_min)
        live_share.append(live.mean())
        all_px.append(plan.var_sample[meas > 0] / meas[meas > 0])
        ratios.append(plan.var_sample[live] / meas[live])
    assert min(live_share) > 0.3
    ratio = np.concatenate(ratios)
    med = float(np.median(ratio))
    # the spread too: most pixels within a factor 2.5 (pooling mixes neighbours at edges). The
    # strata's per-pixel B estimates (renderer.pilot) widened it on the low mountain from 0.84 (seed
    # 3 alone) to 0.70 (the mean of 8 seeds); the strata step of the rates (renderer.
    # strata_rates_kernel) to 0.69, and its give-back (renderer.budget.strata_give_back) brought
    # it to 0.715 on these four seeds pooled (0.712 before the step). Since image_relmse gives the
    # credit back at N = n_min alone (budget.plan: the measured trade), the pixels this looks at
    # keep higher rates, where the median reads higher though the sums agree (a 64-sample pilot's
    # statistics at r_1 = 1, 2, 3, 4, 6 for every pixel: ratio of sums 1.02-1.04, median 1.08,
    # 1.18, 1.27, 1.40, 1.76: the pooled prediction against skewed per-pixel variances): 0.696
    # here, the median 1.183 -> 1.216; 0.693 and 1.203 since the searches' rates that broke the
    # stratified target are dropped (budget.plan)
    within = float(np.mean((ratio > 0.4) & (ratio < 2.5)))
    print(f"{name}: median predicted/measured {med:.3f} ({np.median(np.concatenate(all_px)):.3f} over all "
          f"pixels), {np.mean(live_share):.2f} of the pixels above n_min, within [0.4, 2.5]: {within:.3f}")
    assert 0.8 <= med <= 1.25, med
    assert within > 0.68, within


def test_emitter_edges_get_the_most_camera_rays():
    """Hard case 18: partial coverage of the light gives the largest V_0 in the image, so the
    pixels on the light's edge get more camera samples than the light's interior and the walls."""
    scene = example_scene("cornell", 48)
    job = JobSettings(tolerance=Tolerance(mode="pixel_absolute", value=0.05))
    res = render_to_tolerance(scene, job, seed=2)
    img = res.out.image.mean(axis=2)
    N = res.out.samples
    light = img > 5.0  # the emitter seen directly (radiance ~17; lit walls are < 1)
    assert light.sum() >= 4
    # edge: light pixels with a non-light 4-neighbour, and non-light pixels touching the light
    nb = np.zeros_like(light)
    nb[1:] |= light[:-1]; nb[:-1] |= light[1:]; nb[:, 1:] |= light[:, :-1]; nb[:, :-1] |= light[:, 1:]
    inner = np.zeros_like(light)
    inner[1:-1, 1:-1] = (light[1:-1, 1:-1] & light[:-2, 1:-1] & light[2:, 1:-1]
                         & light[1:-1, :-2] & light[1:-1, 2:])
    edge = (light & ~inner) | (nb & ~light)
    rest = ~light & ~edge
    assert np.median(N[edge]) > 4 * np.median(N[rest]), (np.median(N[edge]), np.median(N[rest]))
    if inner.any():
        assert np.median(N[edge]) > np.median(N[inner])
    assert np.all(np.isfinite(res.out.stderr_predicted))


def test_pixels_beside_the_light_that_see_none_of_it_are_predicted_as_they_render():
    """The pixels around the Cornell box's light that its outline rays found quiet (no emitter
    covers any of them: renderer.emitter_edges.outline_cells) pool without the light's pixels.
    Borrowing the light's V_0 made their predicted variance per sample 3.6x the measured one
    here (median over both seeds' 16 + 16; 1.31 without it), and at 128^2 they took 55% of a
    pixel_relative 0.05 job's camera samples (18% without)."""
    from renderer.emitter_edges import outline_cells
    scene = example_scene("cornell", 48)
    job = JobSettings(tolerance=Tolerance(mode="pixel_absolute", value=0.02))
    ratios = []
    for seed in (1, 2):
        res = render_to_tolerance(scene, job, seed=seed)
        plan = res.schedule.plan
        quiet, _ = outline_cells(res.schedule.edges, plan.N.size)
        meas = measured_variance(scene, plan.rates, 2048, seed=99 + seed)
        live = quiet & (meas > 0)
        assert live.sum() >= 12
        ratios.append(plan.var_sample[live] / meas[live])
    med = float(np.median(np.concatenate(ratios)))
    assert 0.6 <= med <= 1.6, med
