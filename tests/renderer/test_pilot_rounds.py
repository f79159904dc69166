"""The pilot stage's rounds (renderer.pilot_rounds): one round where the pilot sees plenty, doubling
for hits up to the cap, growing where the final stage dwarfs it, and a two-round job's small start."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from conftest import example_scene
from renderer.budget import Tolerance
from renderer.job import JobSettings
from renderer.local import render_to_tolerance
from renderer.pilot_rounds import first_pilot_spp
from renderer.tasks import merge_results, run_tasks


@pytest.mark.parametrize("name", ["cornell", "mountain_low", "mountain_high", "radiosity_box", "gap_room"])
def test_adaptive_pilot_takes_one_round_where_the_pilot_sees_plenty(name):
    """The example scenes (direct light sampled at every vertex) see hundreds of hits in the
    first pilot round even at 16^2 pixels, far above JobSettings.pilot_hits: the adaptive pilot
    adds no round, and every output is bit-identical to a job whose pilot cannot grow."""
    scene = example_scene(name, 16)
    job = JobSettings(tolerance=Tolerance(mode="image_relmse", value=0.05))
    fixed = dataclasses.replace(job, max_pilot_spp=job.pilot_spp)
    a, b = render_to_tolerance(scene, job, seed=3), render_to_tolerance(scene, fixed, seed=3)
    assert a.schedule.pilot_rounds == 1 and a.summary["pilot"]["rounds"] == 1
    assert a.summary["pilot"]["spp"] == first_pilot_spp(job) and a.summary["pilot"]["hits"] > 4 * job.pilot_hits
    for name_ in ("image", "samples", "rates", "stderr_predicted"):
        assert np.array_equal(getattr(a.out, name_), getattr(b.out, name_)), name_
    assert a.summary["final_predicted"] == b.summary["final_predicted"]


def test_adaptive_pilot_doubles_until_it_has_its_hits_or_its_cap():
    """A pilot with too few hits (a 4 x 4 image at 2 samples per pixel: at most 32 hits) doubles,
    samples P .. 2P - 1 of every pixel on the pilot stream, until the image-wide Kish count of
    nonzero samples reaches pilot_hits, or the cap; and the rounds merge to exactly the pilot one
    round of the final size gives, up to the merge's rounding."""
    from renderer.pilot_rounds import more_pilot, pilot_hits, pilot_rounds, pilot_tasks

    scene = example_scene("cornell", 4)
    job = JobSettings(tolerance=Tolerance(mode="image_relmse", value=0.05), pilot_spp=2, tile=2)
    res = render_to_tolerance(scene, job, seed=0)
    spp = res.summary["pilot"]["spp"]
    assert spp > 2 and res.schedule.pilot_rounds == pilot_rounds(spp, job) == int(np.log2(spp / 2)) + 1
    assert pilot_hits(res.pilot) >= job.pilot_hits and (res.pilot.count == spp).all()
    assert more_pilot(res.pilot, 4, 4, job) == []
    one = pilot_tasks(4, 4, job, 0, spp)  # the same samples in one round
    sums, _ = merge_results(16, one, run_tasks(scene, one, 0), levels=len(job.pilot_rates))
    np.testing.assert_allclose(sums.mean, res.pilot.mean, rtol=1e-12, atol=0)
    nxt = more_pilot(sums, 4, 4, dataclasses.replace(job, pilot_hits=1e9))  # wants more: the next round
    assert all((t.sample_start == spp).all() and (t.sample_count == spp).all() and t.pilot for t in nxt)
    capped = dataclasses.replace(job, pilot_hits=1e9, max_pilot_spp=5)
    assert render_to_tolerance(scene, capped, seed=0).summary["pilot"]["spp"] == 5  # 2, 4, then 5


def test_the_pilot_grows_where_the_final_stage_dwarfs_it():
    """The pilot doubles (pilot_spp -> cost_pilot_spp) only while the final stage is predicted to
    cost more than pilot_cost_ratio times it, and only where the plan's N is the final word: a
    tight tolerance on the Cornell box takes the second round in one final round, not where the
    final samples re-allocate the plan's second half; a loose one does not, nor does a final
    stage the size of the pilot; the rule's rough estimate is within a few times the plan's own
    prediction; and the grown pilot is bit-identical to one of cost_pilot_spp samples rendered in
    one round."""
    from renderer.pilot_rounds import final_rays_estimate

    scene = example_scene("cornell", 24)
    two = JobSettings(tolerance=Tolerance(mode="image_relmse", value=5e-4))
    assert render_to_tolerance(scene, two, seed=2).summary["pilot"]["spp"] == two.pilot_spp == 4
    tight = dataclasses.replace(two, verify=dataclasses.replace(two.verify, share=1.0))
    loose = dataclasses.replace(tight, tolerance=Tolerance(mode="image_relmse", value=0.05))
    a, b = render_to_tolerance(scene, tight, seed=2), render_to_tolerance(scene, loose, seed=2)
    assert a.summary["pilot"]["spp"] == tight.cost_pilot_spp == 8 and a.summary["pilot"]["rounds"] == 2
    assert b.summary["pilot"]["spp"] == loose.pilot_spp == 4 and b.summary["pilot"]["rounds"] == 1
    est = final_rays_estimate(a.pilot, tight)
    assert est > tight.pilot_cost_ratio * a.pilot.rays.sum()
    assert 0.2 < est / a.schedule.plan.total_rays < 5
    one = dataclasses.replace(tight, pilot_spp=8, cost_pilot_spp=8)  # the same samples, one round
    c = render_to_tolerance(scene, one, seed=2)
    assert c.summary["pilot"]["rounds"] == 1
    np.testing.assert_allclose(c.pilot.mean, a.pilot.mean, rtol=1e-12, atol=0)
    assert np.array_equal(c.pilot.count, a.pilot.count)
    # pixel modes: the same rule, their N = var / tau
    for mode, value, grows in (("pixel_absolute", 0.002, True), ("pixel_relative", 0.5, False)):
        job = dataclasses.replace(tight, tolerance=Tolerance(mode=mode, value=value))
        assert (render_to_tolerance(scene, job, seed=2).summary["pilot"]["spp"] == 8) is grows, mode
    # ... and a pixel_relative job that may take two rounds (its second round sizes each pixel
    # from the final samples) keeps pilot_spp where one in one round grows
    rel = dataclasses.replace(two, tolerance=Tolerance(mode="pixel_relative", value=0.03))
    assert render_to_tolerance(scene, rel, seed=2).summary["pilot"]["spp"] == rel.pilot_spp == 4
    one_round = dataclasses.replace(rel, verify=dataclasses.replace(rel.verify, share=1.0))
    assert render_to_tolerance(scene, one_round, seed=2).summary["pilot"]["spp"] == one_round.cost_pilot_spp
    # pixel_absolute in two rounds grows as in one: its second round scales the plan's N by one
    # image-wide factor (renderer.job.check), so the plan's shape is still the pilot's (with
    # pilot_spp alone the QA sweep's window room and sun-lit heightfield took 11-29% more samples)
    ab = dataclasses.replace(two, tolerance=Tolerance(mode="pixel_absolute", value=0.002))
    assert render_to_tolerance(scene, ab, seed=2).summary["pilot"]["spp"] == ab.cost_pilot_spp


def test_a_two_round_job_starts_its_pilot_small_and_grows_it_where_the_final_stage_dwarfs_it():
    """image_relmse (may take two rounds): the pilot's first round is two_round_start_spp
    samples, doubled to pilot_spp by the cost rule where the final stage is predicted to cost more
    than pilot_cost_ratio times the pilot, never beyond it; a pixel mode keeps pilot_spp."""
    from renderer.pilot_rounds import final_rays_estimate, more_pilot, pilot_tasks

    scene = example_scene("cornell", 16)
    for value, grows in ((0.05, False), (2e-4, True)):
        job = JobSettings(tolerance=Tolerance(mode="image_relmse", value=value))
        assert first_pilot_spp(job) == 2 < job.pilot_spp
        tasks = pilot_tasks(16, 16, job)
        sums, _ = merge_results(256, tasks, run_tasks(scene, tasks, 5), levels=len(job.pilot_rates))
        assert (sums.count == 2).all()
        dwarfs = final_rays_estimate(sums, job) > job.pilot_cost_ratio * float(sums.rays.sum())
        assert dwarfs == grows
        more = more_pilot(sums, 16, 16, job)
        assert bool(more) == grows
        if grows:
            assert all((t.sample_start == 2).all() and (t.sample_count == 2).all() for t in more)
            res = render_to_tolerance(scene, job, seed=5)
            assert res.summary["pilot"]["spp"] == job.pilot_spp and res.summary["pilot"]["rounds"] == 2
    pixel = JobSettings(tolerance=Tolerance(mode="pixel_relative", value=0.05))
    assert first_pilot_spp(pixel) == pixel.pilot_spp


@pytest.mark.parametrize("mode, size", [("pixel_relative", 8), ("image_relmse", 64)])  # 64^2: the sparse round
def test_a_scene_where_nothing_emits_takes_one_pilot_round(mode, size):
    """No round can find a hit where nothing emits: the pilot of a lightless scene grew to
    max_pilot_spp for a black image (a closed white room at max_depth 1024 and 128^2, 8 s of its
    8.2 s; an extreme-input sweep, session 35). It now stops at its first round, the image is
    black and every N is n_min; a sky or a constant environment of any radiance still counts as
    light, and a light the pilot misses still grows it (test_hard_scenes)."""
    from renderer.geometry import compile_scene
    from renderer.scene import load_scene
    from conftest import example_doc

    doc = example_doc("cornell", size)
    doc["materials"]["light"]["emission"] = [0.0, 0.0, 0.0]
    scene = compile_scene(load_scene(doc))
    assert not scene.emits
    job = JobSettings(tolerance=Tolerance(mode=mode, value=0.05))
    res = render_to_tolerance(scene, job, seed=1)
    assert res.summary["pilot"]["rounds"] == 1 and res.summary["pilot"]["hits"] == 0.0
    assert not res.out.image.any() and np.isfinite(res.out.stderr_predicted).all()
    assert (res.schedule.plan.N == job.budget.n_min).all()
    for env in ({"type": "constant", "radiance": [0, 0, 1e-30]},
                {"type": "sky", "zenith": [0, 0, 0], "horizon": [0, 0, 0], "sun_radiance": [1, 0, 0]}):
        assert compile_scene(load_scene({**doc, "environment": env})).emits, env
    assert not compile_scene(load_scene({**doc, "environment": {"type": "sky", "zenith": [0, 0, 0],
                                                                  "horizon": [0, 0, 0]}})).emits
