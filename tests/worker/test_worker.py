"""The worker loop in-process against a real Redis: a whole job, hand-back on stop, poison tasks,
cancellation between chunks."""
from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
import redis
from conftest import reference_image, wait_for

from renderer.scene import load_scene
from service import keys
from service.assembly import image, merge_results
from service.jobs import JobStore
from service.jobspec import JobSpec
from service.scheduling import pilot_tasks
from worker.loop import Worker


def submit(store: JobStore, doc: dict, **kw) -> str:
    scene = load_scene(doc)
    sid = store.put_scene(scene)
    spec = JobSpec(scene_id=sid, **{"spp": 4, "pilot": {"spp": 2}, "tile_size": 16, **kw})
    return store.create(spec, sid, scene.camera.width, scene.camera.height,
                        pilot_tasks(spec, scene.camera.width, scene.camera.height))


@pytest.fixture
def store(r):
    s = JobStore(r)
    s.queue.ensure_groups()
    return s


@pytest.mark.timeout(120)
def test_worker_runs_a_job_to_done_bit_identical(r, store, scene_doc):
    job = submit(store, scene_doc, seed=5)
    handled = Worker(r, block_ms=50).run(idle_exit=0.5)
    assert handled == 4 + 1 + 4
    j = store.get(job)
    assert j.state == "done" and j.get("pilot_done") == 4 and j.get("final_done") == 4
    assert int(r.get(keys.MEM_RESERVED)) == 0  # the job's reservation given back at its end
    merged = merge_results(store.results(job), 32 * 32)
    assert np.array_equal(image(merged.sums, 32, 32), reference_image(scene_doc, 4, 2, 5))
    beat = r.hget(keys.WORKERS, next(iter(r.hkeys(keys.WORKERS))))
    assert b'"state": "stopped"' in beat and b'"tiles_done": 9' in beat


@pytest.mark.timeout(60)
def test_an_idle_worker_says_so_at_once(r, store):
    """The first take carries the heartbeat: a worker with nothing to do reads "idle" well before
    its heartbeat thread's first interval (keys.HEARTBEAT_INTERVAL), not "starting"."""
    w = Worker(r, block_ms=50)
    t = threading.Thread(target=w.run, kwargs={"idle_exit": 1.0})
    t0 = time.monotonic()
    t.start()
    try:
        wait_for(lambda: b'"state": "idle"' in (r.hget(keys.WORKERS, w.consumer) or b""), 5, 0.01,
                 "the idle heartbeat")
        assert time.monotonic() - t0 < keys.HEARTBEAT_INTERVAL / 2
    finally:
        w.stop.set()
        t.join(10)


@pytest.mark.timeout(120)
def test_stop_hands_the_task_back_at_once(r, store, scene_doc, monkeypatch):
    """Stopping mid-task (SIGTERM sets the same event) hands the task back at the next chunk
    boundary: no lease wait, the delivery is not counted, and another worker completes the job."""
    monkeypatch.setattr(keys, "RENDER_CHUNK_SAMPLES", 64)  # many chunk boundaries per task
    job = submit(store, scene_doc, spp=64, pilot={"spp": 32}, tile_size=32)  # one 32k-sample tile
    w1 = Worker(r, block_ms=50)
    t = threading.Thread(target=w1.run)
    t.start()
    wait_for(lambda: w1.current is not None, 60, 0.005, "w1 to start rendering")
    t0 = time.monotonic()
    w1.stop.set()
    t.join(30)
    assert not t.is_alive() and time.monotonic() - t0 < 10
    assert w1.tiles_done == 0
    assert r.hget(keys.job_tries(job), "p0") == b"0"  # the hand-back did not count as a delivery
    assert store.get(job).get("pilot_done") == 0
    w2 = Worker(r, block_ms=50)
    assert w2.run(idle_exit=0.5) == 3  # p0, scheduling, f0: taken at once, no lease to wait for
    assert store.get(job).state == "done"


@pytest.mark.timeout(120)
def test_poison_task_is_dead_lettered_and_other_jobs_continue(r, store, scene_doc):
    poison = submit(store, scene_doc, priority=9)
    healthy = submit(store, scene_doc, priority=1)
    r.hset(keys.job_tasks(poison), "p0", b"not a task")  # fails every worker that takes it
    w = Worker(r, block_ms=50)
    w.run(idle_exit=0.5)
    j = store.get(poison)
    assert j.state == "failed"
    assert "CodecError" in j.get("error") and f"after {keys.MAX_DELIVERIES} deliveries" in j.get("error")
    dead = r.xrange(keys.DEAD_LETTER)
    assert [(e[1][b"job"].decode(), e[1][b"task"]) for e in dead] == [(poison, b"p0")]
    assert store.get(healthy).state == "done"
    assert r.xlen(keys.stream(9)) == 0  # the failed job's queued tiles were dropped, not rendered


@pytest.mark.timeout(120)
def test_cancel_stops_a_task_between_chunks(r, store, scene_doc, monkeypatch):
    monkeypatch.setattr(keys, "RENDER_CHUNK_SAMPLES", 64)
    job = submit(store, scene_doc, spp=64, pilot={"spp": 32}, tile_size=32)
    w = Worker(r, block_ms=50)
    t = threading.Thread(target=w.run, kwargs={"idle_exit": 0.3})
    t.start()
    wait_for(lambda: w.current is not None, 60, 0.005, "the worker to start rendering")
    assert store.cancel(job) == (True, "pilot")
    t.join(30)
    assert not t.is_alive() and w.tiles_done == 0
    assert r.hlen(keys.job_results(job)) == 0 and store.get(job).state == "cancelled"
    assert w.queue.pending(keys.stream(5)) == []


@pytest.mark.timeout(120)
def test_final_tasks_are_queued_longest_predicted_first(r, store, scene_doc):
    """The scheduling task queues the final tasks by predicted rays, largest first (the small
    remainders last, so workers run out of work together); task numbers, which fix the merge
    order, are unchanged: f0.. are the renderer's cut in order."""
    from renderer.tasks import longest_first
    from service.codec import unpack_arrays
    from service.scheduling import TaskSpec

    job = submit(store, scene_doc, spp=None, tolerance={"mode": "image_relmse", "value": 0.02},
                 pilot={"spp": 4, "rates": [2, 2]}, task_rays=8_000, seed=2)
    assert Worker(r, block_ms=50).run(max_tasks=4 + 1) == 5  # the pilot tiles and the scheduling task
    queued = [f[b"task"].decode() for _, f in r.xrange(keys.stream(keys.PRIORITY_DEFAULT))]
    n = int(store.get(job).get("final_total"))
    # all of them, or the queue window's first (the rest wait in the job's backlog, in order)
    assert n > 3 and len(queued) == min(n, int(store.get(job).get("in_queue")))
    tasks = [TaskSpec.unpack(r.hget(keys.job_tasks(job), f"f{i}")) for i in range(n)]
    cost = unpack_arrays(r.hget(keys.job_plan(job), "cost"))["cost"]
    rays = [float(np.sum(t.sample_count * np.maximum(cost[t.pixels], 1))) for t in tasks]
    assert queued == [f"f{i}" for i in longest_first(tasks, cost)][:len(queued)]
    assert [rays[int(t[1:])] for t in queued] == sorted(rays, reverse=True)[:len(queued)]
    assert rays[int(queued[0][1:])] > rays[int(queued[-1][1:])]


@pytest.mark.timeout(180)
def test_the_verification_reads_the_stored_plan_or_plans_again_the_same(r, store, scene_doc):
    """The verification task takes the schedule the scheduling task stored with the plan
    (service.scheduling.stored_check) rather than planning again; a plan hash without those
    fields (a plan from an older worker) is planned again from the pilot results. Both give the
    same top-up tasks and the same image, bit for bit."""
    from service.assembly import merge_results

    images, topups = [], []
    for strip in (False, True):
        job = submit(store, scene_doc, spp=None, tolerance={"mode": "image_relmse", "value": 0.004},
                     pilot={"spp": 4, "rates": [2, 2]}, task_rays=8_000, seed=5)
        while store.get(job).state not in ("final", "done"):  # pilot and scheduling
            assert Worker(r, block_ms=50).run(max_tasks=1) == 1
        first_round = int(store.get(job).get("final_total"))
        if strip:
            assert r.hdel(keys.job_plan(job), "plan_meta") == 1
        Worker(r, block_ms=50).run(idle_exit=0.5)
        assert int(store.get(job).get("final_total")) > first_round  # the round added tasks
        assert store.get(job).state == "done", store.get(job).get("error")
        tasks = r.hgetall(keys.job_tasks(job))
        topups.append(sorted((k, v) for k, v in tasks.items() if k.startswith(b"f")))
        images.append(merge_results(store.results(job), 32 * 32, include_pilot=False).sums.image())
    assert len(topups[0]) == len(topups[1]) and topups[0] == topups[1]
    assert np.array_equal(images[0], images[1])


@pytest.mark.timeout(120)
def test_a_worker_at_a_full_redis_says_so_and_recovers(r, store, scene_doc):
    """At its maxmemory Redis refuses every HSET. An idle worker's heartbeat still gets through
    (queue.HEARTBEAT runs with allow-oom): it reads "idle", not "lost". A task taken then cannot
    start: the worker reads "redis-full"; with room again it takes the task over and the job ends."""
    r.config_set("maxmemory-policy", "noeviction")
    w = Worker(r, block_ms=50, lease_ms=1000)
    t = threading.Thread(target=w.run)
    try:
        t.start()
        wait_for(lambda: b'"state": "idle"' in (r.hget(keys.WORKERS, w.consumer) or b""), 5, 0.01,
                 "the idle heartbeat")
        r.config_set("maxmemory", 1)  # below used_memory: every plain write is refused
        with pytest.raises(redis.OutOfMemoryError):
            r.hset(keys.WORKERS, "someone", "x")
        beat = lambda: json.loads(r.hget(keys.WORKERS, w.consumer))  # noqa: E731
        first = beat()["last_heartbeat"]
        wait_for(lambda: beat()["last_heartbeat"] > first, keys.HEARTBEAT_INTERVAL + 5, 0.05,
                 "a heartbeat while full")
        (status,) = store.workers()
        assert status["state"] == "idle" and status["heartbeat_age"] < keys.WORKER_LOST_AFTER

        r.config_set("maxmemory", 0)
        job = submit(store, scene_doc, seed=5)  # written with room; its tasks taken while full
        r.config_set("maxmemory", 1)
        wait_for(lambda: beat()["state"] == "redis-full", keys.HEARTBEAT_INTERVAL + 5, 0.02,
                 "the redis-full heartbeat")
        assert store.get(job).state != "done"
        r.config_set("maxmemory", 0)
        wait_for(lambda: store.get(job).state == "done", 60, 0.1, "the job done after the fault")
        assert beat()["state"] in ("idle", "busy")
    finally:
        r.config_set("maxmemory", 0)
        w.stop.set()
        t.join(10)


@pytest.mark.timeout(120)
def test_a_worker_refused_a_command_by_redis_waits_for_it_and_recovers(r, redis_url, store, scene_doc):
    """An ACL user not allowed a command the worker runs (here EVALSHA, every queue script): the
    worker backs off and tries again, as through an outage, and takes the job once the user is
    allowed. The NoPermissionError ended the process with a traceback (and a pool restarted its
    children into it every 5 s)."""
    from service.redis_conn import connect

    r.execute_command("ACL", "SETUSER", "limited", "on", ">limited-pass-0123", "~*", "&*", "+@all", "-evalsha", "-eval")
    job = submit(store, scene_doc, seed=5)
    w = Worker(connect(redis_url.replace("redis://", "redis://limited:limited-pass-0123@")), block_ms=50)
    t = threading.Thread(target=w.run)
    try:
        t.start()
        wait_for(lambda: w.state == "redis-down", 10, 0.02, "the worker backing off")
        time.sleep(0.5)
        assert t.is_alive() and store.get(job).state == "queued"
        r.execute_command("ACL", "SETUSER", "limited", "+evalsha", "+eval")
        wait_for(lambda: store.get(job).state == "done", 60, 0.1, "the job done once the user may run scripts")
    finally:
        w.stop.set()
        t.join(10)
        r.execute_command("ACL", "DELUSER", "limited")


@pytest.mark.timeout(60)
def test_a_busy_worker_says_so_from_its_tasks_start(r, store, scene_doc, monkeypatch):
    """The heartbeat goes with the task's START: a worker reads "busy" with its job and task while
    the task runs, not "idle" (the take's) until the heartbeat thread's next beat, 2 s on."""
    from worker import handlers

    running, release = threading.Event(), threading.Event()
    real = handlers.HANDLERS[keys.KIND_PILOT]

    def held(ctx, d):
        running.set()
        release.wait(30)
        return real(ctx, d)

    monkeypatch.setitem(handlers.HANDLERS, keys.KIND_PILOT, held)
    monkeypatch.setattr(keys, "HEARTBEAT_INTERVAL", 30.0)  # only the start's heartbeat can tell
    job = submit(store, scene_doc, seed=5)
    w = Worker(r, block_ms=50)
    t = threading.Thread(target=w.run, kwargs={"idle_exit": 0.5})
    t.start()
    try:
        assert running.wait(30)
        beat = json.loads(r.hget(keys.WORKERS, w.consumer))
        assert beat["state"] == "busy" and beat["job"] == job and beat["task"] == w.current.task_id
        (status,) = store.workers()
        assert status["state"] == "busy" and status["job"] == job
    finally:
        release.set()
        monkeypatch.setitem(handlers.HANDLERS, keys.KIND_PILOT, real)
        t.join(60)
    assert store.get(job).state == "done"
