"""The scheduling handler against a real Redis when its delivery is stale or its job ended: it
writes nothing (no task spec, no plan), so queued tasks keep their specs, the image does not
change and no key of a finished job loses its TTL."""
from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest
from conftest import small_scene

from renderer.scene import load_scene
from service import keys
from service.assembly import merge_results
from service.jobs import JobStore
from service.jobspec import JobSpec
from service.scheduling import pilot_tasks
from worker import handlers
from worker.handlers import Abandon
from worker.loop import Worker
from worker.queue import Queue

# A 5 x 5 Cornell box at 2 pilot samples per pixel sees too few light hits: its pilot grows in
# three rounds (renderer.pilot_rounds.more_pilot; tests/service/test_farm_e2e.py checks that case).
TOLERANCE = {"mode": "image_relmse", "value": 0.02}
JOB = dict(tolerance=TOLERANCE, pilot={"spp": 2}, tile_size=4, task_rays=50_000, seed=1)


def submit(store: JobStore, doc: dict, **kw) -> str:
    scene = load_scene(doc)
    sid = store.put_scene(scene)
    spec = JobSpec(scene_id=sid, **{**JOB, **kw})
    return store.create(spec, sid, scene.camera.width, scene.camera.height,
                        pilot_tasks(spec, scene.camera.width, scene.camera.height))


@pytest.fixture
def store(r):
    s = JobStore(r, retention=600)
    s.queue.ensure_groups()
    return s


def stale_schedule_delivery(r, store):
    """A job whose first scheduling task 's' was taken by a worker that then stalled (its lease
    lapsed, test-aged with XCLAIM IDLE); another worker took it over and queued the second pilot
    round. Returns (job, the stalled worker's delivery)."""
    job = submit(store, small_scene(5, 5))
    assert Worker(r, block_ms=50).run(max_tasks=4) == 4  # round 1: four 4x4 tiles
    stalled = Queue(r, "stalled")
    d = stalled.take(block_ms=0)
    assert (d.kind, d.task_id) == (keys.KIND_SCHEDULE, keys.SCHEDULE_TASK_ID)
    stalled.start(d)
    stalled.age_entry(d, keys.LEASE_MS + 1)
    assert Worker(r, block_ms=50).run(max_tasks=1) == 1  # reclaims 's', queues round 2
    j = store.get(job)
    assert (j.state, j.get("pilot_total"), j.get("pilot_rounds")) == ("pilot", 8, 2)
    return job, d


def run_stale(r, d) -> str:
    w = Worker(r, consumer="stalled")
    return handlers.schedule(w._context(), d)


@pytest.mark.timeout(180)
def test_a_stale_scheduler_leaves_queued_specs_and_the_image_alone(r, store):
    """The stalled worker resumes while round 2 is half committed (p4, p5 in; p6, p7 queued):
    it reads 6 pilot results and decides a round p6.. of its own. The guarded commit refuses it
    and it writes no spec: p6, p7 keep their bytes, and the job ends with the local renderer's
    image bit for bit."""
    from renderer.budget import Tolerance
    from renderer.geometry import compile_scene
    from renderer.job import JobSettings
    from renderer.local import render_to_tolerance
    from renderer.tracer import TraceSettings

    job, d = stale_schedule_delivery(r, store)
    assert Worker(r, block_ms=50).run(max_tasks=2) == 2  # p4, p5
    before = r.hgetall(keys.job_tasks(job))
    assert run_stale(r, d) == "duplicate"
    assert r.hgetall(keys.job_tasks(job)) == before  # every spec byte-identical, none added
    assert not r.exists(keys.job_plan(job))

    Worker(r, block_ms=50).run(idle_exit=0.5)
    j = store.get(job)
    assert j.state == "done", j.get("error")
    scene = load_scene(small_scene(5, 5))
    local = render_to_tolerance(compile_scene(scene), JobSettings(
        tolerance=Tolerance(mode="image_relmse", value=0.02), pilot_spp=2, tile=4, task_rays=50_000),
        1, TraceSettings(max_depth=scene.max_depth))
    assert local.schedule.pilot_rounds == 3
    merged = merge_results(store.results(job), 25, include_pilot=False)
    assert np.array_equal(merged.sums.image().reshape(5, 5, 3), local.out.image)


def ttls(r, job: str) -> dict[str, int]:
    """TTL of each existing key of the job (-1: none)."""
    return {k: r.ttl(k) for k in keys.job_keys(job) if r.exists(k)}


@pytest.mark.timeout(120)
def test_a_cancelled_or_stale_scheduler_leaves_no_key_without_the_ttl(r, store):
    """Cancelled while its scheduling task runs, or done before a stale scheduling task finishes:
    the job's keys carry the retention's TTL, and the scheduler writes no plan (it used to DEL and
    HSET the plan hash after the cancel had set the EXPIRE, leaving it for ever)."""
    job = submit(store, small_scene(5, 5), pilot={"spp": 8})  # enough hits: one pilot round
    assert Worker(r, block_ms=50).run(max_tasks=4) == 4
    q = Queue(r, "scheduler")
    d = q.take(block_ms=0)
    q.start(d)
    assert store.cancel(job) == (True, "scheduling")
    with pytest.raises(Abandon):
        handlers.schedule(Worker(r, consumer="scheduler")._context(), d)
    assert not r.exists(keys.job_plan(job))
    assert ttls(r, job) and all(t > 0 for t in ttls(r, job).values()), ttls(r, job)
    assert not r.keys(keys.job_staged(job, "*", "*"))

    job = submit(store, small_scene(5, 5), pilot={"spp": 8})
    assert Worker(r, block_ms=50).run(max_tasks=4) == 4
    d = q.take(block_ms=0)
    q.start(d)
    q.age_entry(d, keys.LEASE_MS + 1)
    Worker(r, block_ms=50).run(idle_exit=0.5)  # reclaims 's' and runs the job to its end
    assert store.get(job).state == "done"
    plan = r.hgetall(keys.job_plan(job))
    with pytest.raises(Abandon):
        handlers.schedule(Worker(r, consumer="scheduler")._context(), d)
    assert r.hgetall(keys.job_plan(job)) == plan
    assert all(t > 0 for t in ttls(r, job).values()), ttls(r, job)
    assert not r.keys(keys.job_staged(job, "*", "*"))  # none staged, or the refused commit's deleted


@pytest.mark.timeout(120)
def test_the_final_stage_never_has_more_tasks_than_the_limit(r, store):
    """limits.max_tasks (the farm's MAX_TASKS, stored by the API) caps the final stage, top-up
    included: with the smallest task_rays the renderer's cut makes dozens of tasks of an 8 x 8
    image; the scheduling stage makes them coarser (the same samples per pixel, fewer tasks)."""
    from renderer import job as rjob
    from service.scheduling import stored_check

    job = submit(store, small_scene(8, 8), pilot={"spp": 8}, task_rays=1000,
                 tolerance={"mode": "image_relmse", "value": 0.01}, limits={"max_tasks": 6})
    assert store.get(job).spec.limits.max_tasks == 6
    Worker(r, block_ms=50).run(idle_exit=0.5)
    j = store.get(job)
    assert j.state == "done", j.get("error")
    assert j.get("pilot_rounds", 1) == 1 and 0 < j.get("final_total") <= 6
    plan, _ = stored_check({k.decode(): v for k, v in r.hgetall(keys.job_plan(job)).items()})
    settings = j.spec.job_settings()
    assert len(rjob.final_tasks(plan, 8, 8, settings)) > 6  # the renderer's own cut: over the limit
    from service.scheduling import TaskSpec
    first = [TaskSpec.unpack(r.hget(keys.job_tasks(job), f"f{i}")) for i in range(j.get("final_total"))]
    count = np.zeros(64, np.int64)
    for t in first:
        np.add.at(count, t.pixels, t.sample_count)
    topup = json.loads(j.get("verdict"))
    assert np.array_equal(count, merge_results(store.results(job), 64, include_pilot=False).sums.count)
    assert np.all(count >= rjob.final_samples(plan, settings)), topup


@pytest.mark.timeout(120)
def test_the_pilot_stage_stops_growing_at_the_task_limit(r, store):
    """The 5 x 5 box's pilot wants three rounds of four tiles (module docstring); with a stage
    limit of 6 tasks it keeps its first round and the job is planned and finished from it."""
    free = submit(store, small_scene(5, 5))
    Worker(r, block_ms=50).run(idle_exit=0.5)
    assert store.get(free).get("pilot_rounds") >= 3  # the premise: unlimited, it grows
    job = submit(store, small_scene(5, 5), limits={"max_tasks": 6})
    Worker(r, block_ms=50).run(idle_exit=0.5)
    j = store.get(job)
    assert j.state == "done", j.get("error")
    assert j.get("pilot_rounds", 1) == 1 and j.get("pilot_total") == 4


def test_the_outputs_start_from_the_first_round_the_verification_task_merged(r, store):
    """The verification task stores its merge of the first final round; the image read while the
    top-up renders, and once the job is done, is that merge with the top-up's results merged
    after it: the same bytes as merging every final result from zeros."""
    from fastapi import BackgroundTasks

    from service.assembly import read_merged
    from service.routers.outputs import merged_sums

    job = submit(store, small_scene(8, 8), pilot={"spp": 8}, task_rays=2_000)
    n = 64
    first_round = None
    checked_preview = False
    for _ in range(400):
        if store.get(job).state == keys.DONE:
            break
        assert Worker(r, block_ms=50).run(max_tasks=1) == 1
        j = store.get(job)
        if j.get("verdict") is None:
            continue
        stored = read_merged(r, keys.job_image(job), n)
        assert stored is not None
        sums, through = stored
        if first_round is None:
            first_round = through
            assert 0 < through < j.get("final_total")  # the top-up's tasks came after it
            head = [kv for kv in store.results(job, "f") if int(kv[0][1:]) < through]
            assert np.array_equal(sums.m2, merge_results(head, n, include_pilot=False).sums.m2)
        every = merge_results(store.results(job, "f"), n, include_pilot=False).sums
        got = merged_sums(store, j, BackgroundTasks())
        for name in ("sum_rgb", "count", "rays", "m2", "mean"):
            assert np.array_equal(getattr(got, name), getattr(every, name)), name
        checked_preview |= j.state != keys.DONE and len(store.results(job, "f")) > through
    j = store.get(job)
    assert j.state == keys.DONE and first_round is not None and checked_preview
    every = merge_results(store.results(job, "f"), n, include_pilot=False).sums
    later = BackgroundTasks()  # the whole merge is stored after the response
    assert np.array_equal(merged_sums(store, j, later).sum_rgb, every.sum_rgb)
    asyncio.run(later())
    assert read_merged(r, keys.job_image(job), n)[1] == j.get("final_total")  # the whole merge now


def test_the_verification_task_reads_the_pilots_values_from_the_plan_not_its_results(r, store):
    """With the pilot's results deleted once the job is scheduled, the verification task (which
    takes the pilot's values from the plan hash) verdicts and tops up as before: the same top-up,
    the same image bit for bit as the same job with its pilot results kept."""
    def run(drop_pilot: bool) -> tuple[str, np.ndarray]:
        job = submit(store, small_scene(8, 8), pilot={"spp": 8}, task_rays=5_000)
        for _ in range(400):
            j = store.get(job)
            if j.state == keys.DONE:
                break
            if drop_pilot and j.get("final_total") and j.get("verdict") is None:
                pilot_ids = [k for k in r.hkeys(keys.job_results(job)) if k.startswith(b"p")]
                if pilot_ids:
                    r.hdel(keys.job_results(job), *pilot_ids)
            assert Worker(r, block_ms=50).run(max_tasks=1) == 1
        j = store.get(job)
        assert j.state == keys.DONE, j.get("error")
        merged = merge_results(store.results(job, "f"), 64, include_pilot=False).sums
        return j.get("verdict"), merged.image()

    kept, dropped = run(False), run(True)
    assert json.loads(dropped[0])["extra_camera_samples"] > 0 and dropped[0] == kept[0]
    assert np.array_equal(dropped[1], kept[1])


def test_a_cancel_while_the_verification_task_stores_its_merge_leaves_no_image(r, store, monkeypatch):
    """The verification task queues the top-up, then stores the first round's merge: a cancel
    between the two deleted the job's keys first, and the merge must not come back after it."""
    job = submit(store, small_scene(8, 8), pilot={"spp": 8}, task_rays=5_000)
    real = handlers.write_merged

    def cancelled_first(*a, **kw):
        assert store.cancel(job)[0]
        return real(*a, **kw)

    monkeypatch.setattr(handlers, "write_merged", cancelled_first)
    for _ in range(400):
        if store.get(job).state == keys.CANCELLED or not Worker(r, block_ms=50).run(max_tasks=1):
            break
    assert store.get(job).state == keys.CANCELLED and store.get(job).get("verdict") is not None
    assert not r.exists(keys.job_image(job))
