"""Pure parts of the farm: array codec, settings, task cutting by predicted cost, canonical merge."""
from __future__ import annotations

import numpy as np
import pytest

from renderer.accum import PilotSums, SampleSums
from service.assembly import merge_results, pack_result, task_key
from service.codec import CodecError, from_hash, pack_arrays, to_hash, unpack_arrays
from service.jobspec import JobSpec
from service.scheduling import FinalPlan, TaskSpec, cut_final, pilot_tasks, plan_final
from service.settings import Settings


def test_codec_round_trip_is_exact_and_little_endian():
    a = {"f": np.linspace(0, 1, 12).reshape(3, 4), "i": np.arange(5, dtype=">i8"),
         "b": np.array([True, False]), "e": np.zeros((0, 3))}
    data = pack_arrays(a)
    assert b"pickle" not in data and data[:4] == b"TFA1"
    out = unpack_arrays(data)
    for k in a:
        assert out[k].dtype.str in ("<f8", "<i8", "|b1") and np.array_equal(out[k], a[k])
    assert out["i"].dtype.str == "<i8"


@pytest.mark.parametrize("bad", [b"", b"TFA1", b"TFA1\xff\xff\xff\xff{}", b"\x80\x04pickle",
                                 pack_arrays({"x": np.zeros(4)})[:-1],
                                 pack_arrays({"x": np.zeros(4)}) + b"\0"])
def test_codec_rejects_garbage(bad):
    with pytest.raises(CodecError):
        unpack_arrays(bad)


def test_codec_refuses_object_arrays_and_forged_dtypes():
    with pytest.raises(CodecError):
        pack_arrays({"o": np.array([object()])})
    forged = pack_arrays({"x": np.zeros(2)}).replace(b'"<f8"', b'"|O8"')
    with pytest.raises(CodecError):
        unpack_arrays(forged)


def test_dataclass_hash_round_trip():
    s = SampleSums.zeros(3)
    s.sum_rgb[:] = 2.5
    s.count[:] = [1, 2, 3]
    back = from_hash(SampleSums, {k.encode(): v for k, v in to_hash(s, "sums").items()}, "sums")
    assert all(np.array_equal(getattr(back, f), getattr(s, f)) for f in ("sum_rgb", "count", "m2"))
    assert from_hash(PilotSums, {}, "pilot") is None


def test_settings_read_redis_url_with_password_and_tls(monkeypatch):
    monkeypatch.setenv("REDIS_URL", "rediss://:s3cret@redis.example:6380/2")
    s = Settings()
    assert s.redis_url.startswith("rediss://") and s.redacted_url() == "rediss://:***@redis.example:6380/2"
    monkeypatch.setenv("TOLFARM_REDIS_URL", "redis://other:1/0")
    assert Settings().redis_url == "redis://other:1/0"  # the prefixed name wins
    with pytest.raises(ValueError):
        Settings(redis_url="http://nope")


def spec(**kw) -> JobSpec:
    return JobSpec(scene_id="0" * 64, **{"spp": 9, "pilot": {"spp": 1}, "tile_size": 4, **kw})


def test_pilot_tiles_cover_every_pixel_once():
    tasks = pilot_tasks(spec(), 10, 7)
    assert len(tasks) == 3 * 2
    pix = np.concatenate([t.pixels for t in tasks])
    assert np.array_equal(np.sort(pix), np.arange(70))
    assert all((t.sample_count == 1).all() and (t.sample_start == 0).all() for t in tasks)


def covered(tasks: list[TaskSpec], n: int) -> np.ndarray:
    """Per pixel, the sample indices the tasks cover, checked to be contiguous and disjoint."""
    nxt = np.zeros(n, np.int64)
    for t in tasks:
        assert np.unique(t.pixels).size == t.pixels.size  # a task lists a pixel once
        assert (t.sample_start == nxt[t.pixels]).all()  # ranges in increasing task order
        nxt[t.pixels] += t.sample_count
    return nxt


def test_final_tasks_have_equal_predicted_cost_not_equal_area():
    w, h = 16, 16
    cost = np.ones(w * h)
    cost[:16] = 40.0  # a bright first row: 40 rays per sample
    plan = FinalPlan(np.zeros(w * h, np.int64), np.full(w * h, 8, np.int64), None, cost)
    tasks = cut_final(plan, w, h, 4)
    assert (covered(tasks, w * h) == 8).all()
    costs = np.array([np.sum(t.sample_count * cost[t.pixels]) for t in tasks])
    target = costs.sum() / 16
    assert len(tasks) in (16, 17) and costs.max() <= 1.5 * target
    sizes = [t.pixels.size for t in tasks]
    assert min(sizes) < 8 and max(sizes) > 16  # expensive pixels come in small tasks


def test_a_pixel_costlier_than_a_task_is_split_into_sample_ranges():
    w, h = 4, 4
    samples = np.ones(w * h, np.int64)
    samples[5] = 1000
    plan = FinalPlan(np.full(w * h, 3, np.int64), samples, None, np.ones(w * h))
    tasks = cut_final(plan, w, h, 2)
    nxt = covered([TaskSpec(t.pixels, t.sample_start - 3, t.sample_count) for t in tasks], w * h)
    assert np.array_equal(nxt, samples)
    pieces = [t for t in tasks if 5 in t.pixels]
    assert len(pieces) >= 3 and max(int(t.sample_count[t.pixels == 5][0]) for t in pieces) < 1000


def test_uniform_plan_and_its_limits():
    pilot = SampleSums.zeros(4)
    pilot.count[:] = 2
    pilot.rays[:] = [2, 4, 6, 8]
    p = plan_final(spec(), 2, 2, pilot, PilotSums.zeros(4, 0))
    assert (p.samples == 8).all() and np.array_equal(p.cost, [1, 2, 3, 4]) and p.predicted_rays == 80
    from service.scheduling import PlanRefused

    with pytest.raises(PlanRefused, match="predicts 80 rays"):
        plan_final(spec(limits={"max_rays": 79}), 2, 2, pilot, PilotSums.zeros(4, 0))


def test_merge_is_in_task_order_whatever_the_arrival_order():
    rng = np.random.default_rng(0)

    def part(pixels, k):
        s = SampleSums.zeros(len(pixels))
        s.count[:] = k
        s.sum_rgb[:] = rng.random((len(pixels), 3)) * k
        s.mean[:] = rng.random(len(pixels))
        s.m2[:] = rng.random(len(pixels))
        return pack_result(np.array(pixels), s, None)

    results = [("p0", part([0, 1], 1)), ("f1", part([1], 3)), ("f0", part([0, 1], 2)), ("p1", part([2], 1))]
    a = merge_results(results, 3)
    b = merge_results(results[::-1], 3)
    assert all(np.array_equal(getattr(a.sums, f), getattr(b.sums, f)) for f in ("sum_rgb", "mean", "m2"))
    assert list(a.sums.count) == [3, 6, 1] and list(a.pilot.count) == [1, 1, 1]
    assert sorted(["f10", "p2", "f9", "p10"], key=task_key) == ["p2", "p10", "f9", "f10"]
    with pytest.raises(CodecError):
        merge_results([("p0", part([5], 1))], 3)  # pixel out of range
    # Each part alone is what the full merge gives for it; a result no wanted part uses is skipped
    img = merge_results(results, 3, include_pilot=False, pilot=False)
    full = merge_results(results, 3, include_pilot=False)
    assert img.tasks == 2 and img.tree is None and not img.pilot.count.any()
    assert all(np.array_equal(getattr(img.sums, f), getattr(full.sums, f)) for f in ("sum_rgb", "mean", "m2"))
    sched = merge_results(results, 3, image=False)
    assert not sched.sums.count.any()
    assert all(np.array_equal(getattr(sched.pilot, f), getattr(a.pilot, f)) for f in ("sum_rgb", "mean", "m2"))



def test_tolerance_plan_and_cut_are_the_renderers():
    """plan_final on a tolerance job is renderer.job.schedule, cut_final is renderer.job.final_tasks
    (on a real pilot of a tiny Cornell box)."""
    from conftest import small_scene

    from renderer.geometry import compile_scene
    from renderer.job import final_tasks, schedule
    from renderer.pilot_rounds import pilot_tasks as r_pilot_tasks
    from renderer.scene import load_scene
    from renderer.tasks import merge_results, run_tasks
    from renderer.tracer import TraceSettings
    from service.jobspec import JobSpec
    from service.scheduling import PlanRefused, cut_final, pilot_tasks, plan_final

    w, h = 12, 8
    spec = JobSpec(scene_id="a" * 64, tolerance={"mode": "pixel_absolute", "value": 0.05},
                   pilot={"spp": 4, "rates": [3, 2]}, tile_size=4, task_rays=2000)
    job = spec.job_settings()
    assert job.pilot_spp == 4 and job.pilot_rates == (3, 2) and job.tile == 4 and job.task_rays == 2000
    ours, theirs = pilot_tasks(spec, w, h), r_pilot_tasks(w, h, job)
    assert len(ours) == len(theirs) == 6
    for a, b in zip(ours, theirs):
        for f in ("pixels", "sample_start", "sample_count", "rates"):
            assert np.array_equal(getattr(a, f), getattr(b, f))
    scene = load_scene(small_scene(w, h))
    res = run_tasks(compile_scene(scene), theirs, 1, TraceSettings(max_depth=scene.max_depth), threads=1)
    sums, tree = merge_results(w * h, theirs, res, levels=2)
    plan = plan_final(spec, w, h, sums, tree)
    ref = schedule(sums, tree, w, h, job)
    assert np.array_equal(plan.samples, ref.plan.N) and np.array_equal(plan.rates, ref.plan.rates)
    assert plan.predicted_error == ref.plan.predicted_error
    assert plan.predicted_rays == int(np.ceil(ref.plan.total_rays))
    got, want = cut_final(plan, w, h, 4), final_tasks(ref.plan, w, h, job)
    assert len(got) == len(want) > 1
    for a, b in zip(got, want):
        for f in ("pixels", "sample_start", "sample_count", "rates"):
            assert np.array_equal(getattr(a, f), getattr(b, f))
    with pytest.raises(PlanRefused, match=f"predicts {plan.predicted_rays} rays"):
        plan_final(spec.model_copy(update={"limits": spec.limits.model_copy(update={"max_rays": 1})}),
                   w, h, sums, tree)
    # a tolerance the renderer's cap of camera samples cannot reach: refused, not done at the cap
    absurd = spec.model_copy(update={"tolerance": spec.tolerance.model_copy(update={"value": 1e-12})})
    with pytest.raises(PlanRefused, match=r"more than the cap of 1048576 camera samples in \d+ pixels: at the cap "
                                          r"the predicted pixel_absolute is .*, not the 1e-12 asked for"):
        plan_final(absurd, w, h, sums, tree)
    # what the verification task reads back from the plan hash is the schedule's plan, to the bit
    import dataclasses

    from service.scheduling import stored_check
    from worker.handlers import plan_arrays
    fields = {k: (v.encode() if isinstance(v, str) else v) for k, v in plan_arrays(plan).items()}
    stored, I = stored_check(fields)
    assert np.array_equal(I, ref.I)
    for f in dataclasses.fields(ref.plan):
        a, b = getattr(stored, f.name), getattr(ref.plan, f.name)
        assert (np.array_equal(a, b) if isinstance(b, np.ndarray) else a == b), f.name
    # a hash without them (a plan stored by an older worker): the verification plans again
    del fields["plan_meta"]
    assert stored_check(fields) is None
    # the pilot's values the verification task reads instead of the pilot's results, to the bit;
    # none stored when the caller gave no pilot (the task then merges the pilot's results)
    from service.scheduling import stored_pilot_values
    assert "pilot_values" not in fields
    back = stored_pilot_values(plan_arrays(plan, sums))
    assert np.array_equal(back.sum_rgb, sums.sum_rgb) and np.array_equal(back.count, sums.count)


def test_a_result_from_a_worker_before_the_sample_halves_still_merges():
    """A result committed by an older worker has no odd-index sums (SampleSums.odd_*): its samples
    count in the even half, so a farm whose workers are upgraded mid-job finishes it."""
    from service.codec import dataclass_arrays, pack_arrays

    s = SampleSums.zeros(2)
    s.count[:] = 4
    s.sum_rgb[:] = 2.0
    s.odd_count[:] = 2
    s.odd_sum_rgb[:] = 1.0
    new = pack_result(np.array([0, 1]), s, None)
    old_arrays = {k: v for k, v in {"pixels": np.array([0, 1]), **dataclass_arrays(s, "sums")}.items()
                  if not k.startswith("sums.odd_")}
    old = pack_arrays(old_arrays)
    m = merge_results([("f0", new), ("f1", old)], 2)
    assert list(m.sums.count) == [8, 8] and list(m.sums.odd_count) == [2, 2]
    (_, _, n_even), (_, _, n_odd) = m.sums.halves()
    assert list(n_even) == [6, 6] and list(n_odd) == [2, 2]


def test_a_jobs_floor_reaches_the_renderers_budget_and_survives_the_store():
    """tolerance.floor (a scene in physical units sets its dark level) is the renderer's
    BudgetSettings.with_floor, in the spec the workers read back; without it, the defaults."""
    from renderer.budget import BudgetSettings
    from service.jobspec import JobSpec

    spec = JobSpec(scene_id="a" * 64, tolerance={"mode": "pixel_relative", "value": 0.05, "floor": 25.0})
    back = JobSpec.model_validate_json(spec.model_dump_json())
    assert back.job_settings().budget == BudgetSettings.with_floor(25.0)
    assert back.job_settings().budget.relmse_eps == 625.0
    plain = JobSpec(scene_id="a" * 64, tolerance={"mode": "image_relmse", "value": 0.05})
    assert plain.job_settings().budget == BudgetSettings()
