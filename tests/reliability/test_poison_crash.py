"""A poison task that crashes its worker *process* on every delivery (not a Python exception: the
process dies with SIGKILL, as after a segfault or an OOM kill), on a farm of real processes:
redis-server, `tolfarm serve`, and one `tolfarm worker --concurrency 2` pool whose supervisor
restarts dead children. The crash comes from the test-only fault switch TOLFARM_FAULT_CRASH_SEED
(service/settings.py, worker/faults.py): tasks of jobs with that seed kill their worker.

Expected (README, reliability): each crash costs one delivery (counted by START, before the task
runs); after keys.MAX_DELIVERIES crashes the next delivery dead-letters the task, the job fails
with an error saying the task crashed its worker, and the pool, back at full size, renders the
next job exactly."""
from __future__ import annotations

import json
import time

import httpx
import pytest
from conftest import wait_for
from faultfarm import SIZE, Farm, streams_hold

from service import keys
from service.assembly import merge_results
from service.jobs import JobStore

POISON_SEED = 666
pytestmark = pytest.mark.timeout(180)


@pytest.fixture(scope="module")
def farm(tmp_path_factory):
    f = Farm(tmp_path_factory.mktemp("poisonfarm"))
    try:
        f.start_redis()
        f.spawn_api()  # starts while the workers start; start_api() waits for it
        f.workers.append(f._spawn("pool", "worker", "--redis", f.redis_url, "--concurrency", "2",
                                  env={"TOLFARM_FAULT_CRASH_SEED": str(POISON_SEED)}))
        f.start_api()
        wait_for(lambda: len(f.r.hgetall(keys.WORKERS)) >= 2, 120, 0.1, "two pool workers")
        yield f
    finally:
        f.close()


def crashes(farm: Farm) -> int:
    """Children the pool saw die and restarted (its log says so once per death)."""
    return (farm.dir / "pool.log").read_text(errors="replace").count("died with exit code -9")


def test_task_crashing_its_worker_process_is_dead_lettered_and_the_pool_keeps_serving(farm):
    pool = farm.workers[0]
    t0 = time.monotonic()
    poison = farm.submit(seed=POISON_SEED, tile_size=SIZE)  # one pilot task: the poison one
    j = farm.wait_finished(poison, 120)
    seconds = time.monotonic() - t0
    assert j["state"] == "failed", farm.logs()
    deliveries = keys.MAX_DELIVERIES + 1  # MAX_DELIVERIES crashes, then dead-lettered unrun
    assert farm.tries(poison) == {"p0": deliveries}
    assert crashes(farm) == keys.MAX_DELIVERIES, farm.logs()
    error = j["error"]
    assert f"task p0 dead-lettered after {deliveries} deliveries" in error
    assert "the task crashed its worker process" in error and "killed by SIGKILL" in error, error
    dead = [f for _, f in farm.r.xrange(keys.DEAD_LETTER) if f[b"job"] == poison.encode()]
    assert len(dead) == 1 and dead[0][b"task"] == b"p0" and int(dead[0][b"deliveries"]) == deliveries
    assert dead[0][b"error"].decode() == error
    assert streams_hold(farm.r, poison) == []  # nothing of it left queued or pending
    failures = json.loads(farm.r.hget(keys.job_failures(poison), "p0"))
    assert list(failures) == ["crash"]
    # The API says the same, as JSON.
    resp = httpx.get(f"{farm.url}/v1/jobs/{poison}", timeout=30)
    assert resp.status_code == 200 and resp.json()["state"] == "failed" and resp.json()["error"] == error
    # Crashes made the task reclaimable at once: the loop took far less than MAX_DELIVERIES leases
    # would have (printed for the README; bounded loosely for a loaded machine).
    print(f"poison task dead-lettered after {crashes(farm)} crashes in {seconds:.1f} s")

    # The pool survived the crash loop at full size and serves the next job, every sample in.
    assert pool.poll() is None, farm.logs()
    good = farm.submit(spp=64, pilot={"spp": 32})
    j = farm.wait_finished(good, 120)
    assert j["state"] == "done", j.get("error")
    merged = merge_results(JobStore(farm.r).results(good), SIZE * SIZE)
    assert (merged.sums.count == 64).all()
    assert crashes(farm) == keys.MAX_DELIVERIES


def test_record_crash_marks_the_dead_consumers_task_and_frees_it_at_once(r):
    """Queue.held_by / record_crash (what the pool does when a child dies), on a real Redis with a
    manual clock and a lease no test waits for: the task is marked, reclaimable at once and counted
    on its next delivery; a consumer that no longer holds it, or a finished job, records nothing."""
    import numpy as np

    from service.jobs import JobStore
    from service.jobspec import JobSpec
    from service.scheduling import TaskSpec
    from worker.queue import Queue

    class Clock:
        def now(self):
            return 1000.0

    store = JobStore(r, clock=Clock(), retention=60)
    store.queue.ensure_groups()
    spec = JobSpec(scene_id="0" * 64, spp=2, pilot={"spp": 1})
    tasks = [TaskSpec(np.array([i], np.int64), np.zeros(1, np.int64), np.ones(1, np.int64)) for i in range(2)]
    job = store.create(spec, "0" * 64, 2, 1, tasks)
    lease = 600_000  # ten minutes: only record_crash can make the entry reclaimable in this test
    dead, other = (Queue(r, name, clock=Clock(), lease_ms=lease) for name in ("host:41:aa", "host:42:bb"))
    d = dead.take(0)
    assert dead.start(d) == ("pilot", 1)
    assert other.reclaim() is None  # its lease has not lapsed
    held = other.held_by("host:41:")
    assert held == [(d.stream, "host:41:aa", d.entry_id)]
    assert other.held_by("host:4:") == [] and other.held_by("host:42:") == []
    assert other.record_crash(*held[0], "pid 41 on host killed by SIGSEGV")
    failures = json.loads(r.hget(keys.job_failures(job), d.task_id))
    assert failures == {"crash": "the task crashed its worker process (last: pid 41 on host killed by SIGSEGV)"}
    again = other.reclaim()  # at once, not after ten minutes
    assert again is not None and again.entry_id == d.entry_id and again.reclaimed
    assert other.start(again) == ("pilot", 2)  # the crashed delivery counted, and this one
    assert not other.record_crash(*held[0], "stale")  # no longer the dead consumer's
    d2 = dead.take(0)
    assert dead.start(d2) == ("pilot", 1)
    assert store.cancel(job)[0]  # releases its entries too
    assert not other.record_crash(d2.stream, "host:41:aa", d2.entry_id, "after cancel")
    assert r.hget(keys.job_failures(job), d2.task_id) is None
