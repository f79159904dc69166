"""Faults survived by a farm of real processes (redis-server with its AOF, `tolfarm serve`, two
`tolfarm worker` processes; see faultfarm.py): each test breaks one part in the middle of a job and
checks that the job still completes with nothing lost and no sample counted twice (every pixel has
exactly spp samples and the image equals an undisturbed render of the same seed bit for bit)."""
from __future__ import annotations

import signal
import time

import httpx
import pytest
from conftest import ThreadServer, api_settings, wait_for
from faultfarm import LEASE_MS, SIZE, SPEC, Farm, job_body, reference, streams_hold, wait_exit

from renderer.scene import load_scene
from service import keys
from service.app import create_app
from service.jobs import JobStore
from service.jobspec import JobSpec
from service.scheduling import pilot_tasks

PILOT = keys.stream(keys.PRIORITY_DEFAULT)
pytestmark = pytest.mark.timeout(240)


@pytest.fixture(scope="module")
def farm(tmp_path_factory):
    f = Farm(tmp_path_factory.mktemp("faultfarm"))
    try:
        f.start_redis()
        f.spawn_api()  # starts while the workers start; start_api() waits for it
        # Rendered once while the API starts; compiles the kernels (numba cache) the workers load.
        reference()
        f.ensure_workers(2)
        f.start_api()
        yield f
    finally:
        f.close()


def test_redis_near_its_memory_limit_refuses_new_jobs_with_507(farm):
    r = farm.r
    used = int(r.info("memory")["used_memory"])
    limit = used + 16 * 2**20
    r.config_set("maxmemory-policy", "noeviction")
    r.config_set("maxmemory", limit)
    filler = []
    try:
        # Into the API's headroom (20 % of maxmemory by default), still below the limit itself; in
        # 256 KiB values, as a single big command's query buffer would itself count as used memory.
        while int(r.info("memory")["used_memory"]) < 0.8 * limit + 2**19 and len(filler) < 200:
            filler.append(f"tf:test:filler:{len(filler)}")
            r.set(filler[-1], b"x" * 2**18)
        n_jobs = r.zcard(keys.JOBS)
        resp = httpx.post(f"{farm.url}/v1/jobs", json=job_body(), timeout=30)
        assert resp.status_code == 507, resp.text
        body = resp.json()
        assert "Redis is nearly full" in body["detail"] and body["maxmemory"] == limit
        assert body["used_memory"] + body["job_bytes"] > 0.8 * limit
        assert r.zcard(keys.JOBS) == n_jobs  # refused before anything was written
        r.delete(*filler)
        job = farm.submit()  # room again: accepted
        assert httpx.delete(f"{farm.url}/v1/jobs/{job}", timeout=30).status_code == 200
    finally:
        r.config_set("maxmemory", 0)
        if filler:
            r.delete(*filler)


def test_cancel_releases_queued_tasks_and_frees_keys_after_retention(farm):
    farm.ensure_workers(2)
    retention = 2
    # A second API process on the same farm (all state is in Redis), with a short retention.
    with ThreadServer(create_app(api_settings(farm.redis_url, retention=retention))) as api, \
            httpx.Client(base_url=api.url, timeout=30) as c:
        resp = c.post("/v1/jobs", json=job_body(tile_size=4))  # 16 tiles: most still queued
        assert resp.status_code == 201, resp.text
        job = resp.json()["id"]
        wait_for(lambda: int(farm.job(job).get("pilot_done", 0)) >= 1, 90, 0.01, "a first commit")
        resp = c.delete(f"/v1/jobs/{job}")
        assert resp.status_code == 200 and resp.json()["state"] == "cancelled", resp.text
        assert streams_hold(farm.r, job) == []  # queued and pending entries released at once
        # its specs and results are freed at once (TRANSITION), its record stays
        assert not farm.r.exists(keys.job_results(job)) and not farm.r.exists(keys.job_tasks(job))
        done = 0
        wait_for(lambda: all(b'"state": "idle"' in farm.r.hget(keys.WORKERS, farm.consumer(w))
                             for w in farm.live_workers()), 10, 0.05, "the workers to go idle")
        assert farm.r.hlen(keys.job_results(job)) == done  # nothing committed after the cancel
        assert 0 < farm.r.ttl(keys.job(job)) <= retention
        wait_for(lambda: not farm.r.keys(f"{keys.job(job)}*"), retention + 10, 0.2,
                 "the cancelled job's keys to expire")
        assert c.get(f"/v1/jobs/{job}").status_code == 404
        listed = c.get("/v1/jobs", params={"state": "cancelled"}).json()["jobs"]
        assert job not in [j["id"] for j in listed]
        assert farm.r.zscore(keys.JOBS, job) is None  # and the indexes forget it


def test_redis_full_mid_job_workers_wait_and_the_job_completes(farm):
    """Redis refusing every write (maxmemory reached) while tiles render: the workers keep their
    tasks pending and back off instead of failing them or dying; once there is room the job
    completes exactly."""
    workers = farm.ensure_workers(2)
    job = farm.submit()
    wait_for(lambda: int(farm.job(job).get("pilot_done", 0)) >= 1, 90, 0.02, "a first commit")
    farm.r.config_set("maxmemory-policy", "noeviction")
    farm.r.config_set("maxmemory", 1)  # below used_memory: every write is refused with OOM
    try:
        time.sleep(3)  # commits, task starts and heartbeats meet the OOM errors
        assert httpx.post(f"{farm.url}/v1/jobs", json=job_body(), timeout=30).status_code == 507
        resp = httpx.post(f"{farm.url}/v1/scenes", json=job_body()["scene"], timeout=30)
        assert resp.status_code == 507 and "Redis is full" in resp.json()["detail"], resp.text
        assert all(w.poll() is None for w in workers), farm.logs()
        assert farm.job(job)["state"] not in keys.TERMINAL
    finally:
        farm.r.config_set("maxmemory", 0)
    farm.wait_finished(job)
    farm.assert_exact_image(job)
    assert all(w.poll() is None for w in workers)


def test_poison_task_dead_lettered_job_fails_workers_serve_on(farm):
    workers = farm.ensure_workers(2)
    healthy = farm.submit(priority=1)
    store = JobStore(farm.r)
    scene = load_scene(job_body()["scene"])
    sid = store.put_scene(scene)
    spec = JobSpec(scene_id=sid, **{**SPEC, "priority": 9})
    tiles = pilot_tasks(spec, SIZE, SIZE)
    for w in workers:  # a few ms (far inside the lease): p0 is corrupt before any worker reads it
        farm.pause(w)
    try:
        poison = store.create(spec, sid, SIZE, SIZE, tiles)
        farm.r.hset(keys.job_tasks(poison), "p0", b"not a task")
    finally:
        for w in workers:
            farm.resume(w)
    j = farm.wait_finished(poison)
    assert j["state"] == "failed"
    assert f"task p0 dead-lettered after {keys.MAX_DELIVERIES} deliveries" in j["error"]
    assert "CodecError" in j["error"]
    dead = [e for _, e in farm.r.xrange(keys.DEAD_LETTER) if e[b"job"] == poison.encode()]
    assert [e[b"task"] for e in dead] == [b"p0"] and int(dead[0][b"deliveries"]) == keys.MAX_DELIVERIES
    farm.wait_finished(healthy)
    farm.assert_exact_image(healthy)
    assert all(w.poll() is None for w in workers)
    wait_for(lambda: not streams_hold(farm.r, poison), 10, 0.1, "the failed job's tiles to be dropped")


@pytest.mark.parametrize("first", ["other", "late"])
def test_slow_worker_past_its_lease_commits_late(farm, first):
    """A worker frozen (SIGSTOP) mid-tile past its lease: another reclaims the tile. If the other
    commits first the late result is ignored; if the late owner commits first it is counted and
    the other's is ignored. Either way the tile counts once."""
    workers = farm.ensure_workers(2)
    job = farm.submit()
    slow, entry, task = farm.busy(PILOT)
    fast = next(w for w in workers if w is not slow)
    fast_name = farm.consumer(fast)
    results = keys.job_results(job)
    farm.pause(slow)
    try:
        if first == "other":
            wait_for(lambda: farm.r.hexists(results, task), 90, 0.02, "the other worker's commit")
            farm.resume(slow)
        else:
            wait_for(lambda: farm.owner(PILOT, entry) == fast_name, 90, 0.005, "the reclaim")
            farm.pause(fast)
            assert not farm.r.hexists(results, task)
            farm.resume(slow)
            wait_for(lambda: farm.r.hexists(results, task), 90, 0.02, "the late commit")
            assert farm.r.hlen(results) >= 1 and farm.owner(PILOT, entry) is None  # counted
            farm.resume(fast)
    finally:
        for w in (slow, fast):
            farm.resume(w)
    farm.wait_finished(job)
    farm.assert_exact_image(job)
    assert farm.tries(job)[task] >= 2
    assert all(w.poll() is None for w in workers)


def test_redis_killed_and_restarted_from_its_aof_mid_job(farm):
    workers = farm.ensure_workers(2)
    job = farm.submit()
    wait_for(lambda: int(farm.job(job).get("pilot_done", 0)) >= 1, 90, 0.02, "a first commit")
    farm.kill_redis()
    down = time.monotonic()
    with httpx.Client(base_url=farm.url, timeout=15) as c:
        for method, path, body in (("GET", f"/v1/jobs/{job}", None), ("GET", "/v1/jobs", None),
                                   ("POST", "/v1/jobs", job_body()), ("GET", "/v1/workers", None),
                                   ("GET", "/readyz", None)):
            resp = c.request(method, path, json=body)
            assert resp.status_code == 503, (method, path, resp.status_code, resp.text)
            assert "Redis is unreachable" in resp.json()["detail"], resp.text
            assert "Traceback" not in resp.text
        assert c.get("/healthz").status_code == 200  # the process itself is fine
    time.sleep(max(0.0, 2.0 - (time.monotonic() - down)))  # the workers meet the outage too
    farm.start_redis()
    farm.wait_finished(job)
    farm.assert_exact_image(job)
    assert all(w.poll() is None for w in workers)  # rode it out with backoff
    assert httpx.get(f"{farm.url}/v1/jobs/{job}", timeout=10).json()["state"] == "done"
    assert "Traceback" not in (farm.dir / "api.log").read_text()


def test_api_restarted_mid_job_loses_nothing_and_schedules_once(farm):
    workers = farm.ensure_workers(2)
    job = farm.submit()
    wait_for(lambda: int(farm.job(job).get("pilot_done", 0)) >= 1, 90, 0.02, "a first commit")
    for w in workers:  # hold the job mid-pilot across the restart
        farm.pause(w)
    try:
        before = farm.job(job)
        farm.kill_api()
        farm.start_api()
        st = httpx.get(f"{farm.url}/v1/jobs/{job}", timeout=10).json()
        assert st["state"] == before["state"] == "pilot"
        assert st["progress"]["pilot"]["tasks_done"] == int(before["pilot_done"]) >= 1
    finally:
        for w in workers:
            farm.resume(w)
    farm.wait_finished(job)
    farm.assert_exact_image(job)
    tries, j = farm.tries(job), farm.job(job)
    # The scheduling stage ran once: one delivery of its task, one set of final tasks, each once.
    assert tries["s"] == 1
    assert [tries[f"f{i}"] for i in range(int(j["final_total"]))] == [1] * int(j["final_total"])


def test_sigterm_hands_the_task_back_at_once_and_exits_0(farm):
    farm.ensure_workers(2)
    job = farm.submit()
    w, entry, task = farm.busy(PILOT)
    name = farm.consumer(w)
    w.send_signal(signal.SIGTERM)
    code, took = wait_exit(w, 20)
    assert code == 0 and took < 15, (code, took)
    # Nothing left leased to it: its task was committed or handed back, not left to the lease.
    pending = farm.r.xpending_range(PILOT, keys.GROUP, min="-", max="+", count=100)
    assert all(p["consumer"].decode() != name for p in pending)
    farm.wait_finished(job)
    farm.assert_exact_image(job)
    # One counted delivery: the hand-back did not count, and nobody had to reclaim it.
    assert farm.tries(job)[task] == 1
    beats = {n.decode(): b for n, b in farm.r.hgetall(keys.WORKERS).items()}
    assert b'"state": "stopped"' in beats[name]


def test_sigkilled_worker_task_is_reclaimed_after_the_lease(farm):
    farm.ensure_workers(2)
    job = farm.submit()
    w, entry, task = farm.busy(PILOT)
    victim = farm.consumer(w)
    w.kill()
    w.wait(10)
    killed = time.monotonic()
    assert farm.owner(PILOT, entry) == victim  # killed mid-tile: uncommitted, leased to the dead
    wait_for(lambda: farm.owner(PILOT, entry) != victim, 60, 0.05, "the reclaim")
    # Not before the lease lapsed: it was last renewed at most a third of a lease before the kill.
    assert time.monotonic() - killed >= 2 / 3 * LEASE_MS / 1000 - 0.1
    farm.wait_finished(job)
    farm.assert_exact_image(job)
    assert farm.tries(job)[task] >= 2  # delivered again, to the survivor
