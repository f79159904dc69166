"""GET /metrics over HTTP against a real Redis and real workers: the numbers are computed from Redis at
scrape time, so two API processes on one farm report the same values."""
from __future__ import annotations

import time

import httpx
import pytest
from conftest import ThreadServer, api_settings, free_port
from prometheus_client.parser import text_string_to_metric_families

from service import keys
from service.app import create_app
from service.metrics import FarmCollector, MeteredQueue, latency_bucket
from worker.loop import Worker


def scrape(url: str) -> dict[tuple, float]:
    """{(sample name, sorted label items): value} of one GET /metrics."""
    resp = httpx.get(url + "/metrics", timeout=30)
    assert resp.status_code == 200 and resp.headers["content-type"].startswith("text/plain")
    return {(s.name, tuple(sorted(s.labels.items()))): s.value
            for fam in text_string_to_metric_families(resp.text) for s in fam.samples}


def value(m: dict, name: str, **labels) -> float:
    return m[(name, tuple(sorted(labels.items())))]


def submit(http, scene_doc, **kw) -> dict:
    resp = http.post("/v1/jobs", json={"scene": scene_doc, "spp": 4, "pilot": {"spp": 2}, "tile_size": 16, **kw})
    assert resp.status_code == 201, resp.text
    return resp.json()


@pytest.mark.timeout(120)
def test_queued_tasks_count_those_behind_a_jobs_window(http, api, scene_doc, r):
    """A job of more tasks than its window (fair share: service.keys.QUEUE_WINDOW_MIN with no
    workers) has the rest in its backlog, and they are queued tasks all the same."""
    submit(http, scene_doc, tile_size=8)  # 32 x 32 in 8-pixel tiles: 16 pilot tasks
    assert r.xlen(keys.stream(keys.PRIORITY_DEFAULT)) == keys.QUEUE_WINDOW_MIN < 16
    assert value(scrape(api), "tolfarm_tasks_queued", stream=str(keys.PRIORITY_DEFAULT)) == 16


@pytest.mark.timeout(120)
def test_queued_and_in_flight_follow_the_streams(http, api, scene_doc, r):
    submit(http, scene_doc, priority=7)  # 32 x 32 in 16-pixel tiles: 4 pilot tasks
    m = scrape(api)
    assert value(m, "tolfarm_jobs", state="queued") == 1
    assert value(m, "tolfarm_jobs", state="done") == 0
    assert value(m, "tolfarm_tasks_queued", stream="7") == 4
    assert value(m, "tolfarm_tasks_in_flight", stream="7") == 0
    q = MeteredQueue(r, "probe")
    q.ensure_groups()  # the test flushed Redis after the API created them
    d = q.take(0)
    q.start(d)  # the job is now in its pilot
    m = scrape(api)
    assert value(m, "tolfarm_tasks_queued", stream="7") == 3
    assert value(m, "tolfarm_tasks_in_flight", stream="7") == 1
    assert value(m, "tolfarm_jobs", state="pilot") == 1 and value(m, "tolfarm_jobs", state="queued") == 0

    # a dead-lettered task: counted as a failure, the job fails, the dead-letter stream grows
    assert q.fail(d, "boom", dead=True) == "dead"
    m = scrape(api)
    assert value(m, "tolfarm_dead_letters") == 1
    assert value(m, "tolfarm_task_failures_total", kind="pilot") == 1
    assert value(m, "tolfarm_jobs", state="failed") == 1
    assert value(m, "tolfarm_tasks_in_flight", stream="7") == 0


@pytest.mark.timeout(180)
def test_a_rendered_job_counts_tasks_rays_latency_and_two_apis_agree(http, api, redis_url, scene_doc, r):
    job = submit(http, scene_doc)
    # a task taken by a consumer that then "dies": its lease lapses and the worker reclaims it
    dead = MeteredQueue(r, "dead-consumer")
    dead.ensure_groups()
    lost = dead.take(0)
    dead.age_entry(lost, keys.LEASE_MS + 1)
    assert Worker(r, block_ms=50).run(idle_exit=0.5) == 4 + 1 + 4
    st = http.get(f"/v1/jobs/{job['id']}").json()
    assert st["state"] == "done"
    rays = st["progress"]["pilot"]["rays_done"] + st["progress"]["final"]["rays_done"]

    with ThreadServer(create_app(api_settings(redis_url))) as second:
        a, b = scrape(api), scrape(second.url)
    # nothing is counted in an API process; the rays-per-second gauge is left out because it depends
    # on the scrape's time (the two scrapes can straddle a rate bucket's edge); it is checked below
    # with an injected clock
    windowed = ("tolfarm_rays_per_second", ())
    assert {k: v for k, v in a.items() if k != windowed} == {k: v for k, v in b.items() if k != windowed}
    assert value(a, "tolfarm_jobs", state="done") == 1
    assert value(a, "tolfarm_tasks_committed_total", kind="pilot") == 4
    assert value(a, "tolfarm_tasks_committed_total", kind="schedule") == 1
    assert value(a, "tolfarm_tasks_committed_total", kind="final") == 4
    assert value(a, "tolfarm_rays_total") == rays > 0
    assert value(a, "tolfarm_tasks_reclaimed_total") == 1
    assert value(a, "tolfarm_tasks_queued", stream="5") == value(a, "tolfarm_tasks_in_flight", stream="5") == 0
    assert value(a, "tolfarm_workers", state="stopped") == 1
    for kind, n in (("pilot", 4), ("schedule", 1), ("final", 4)):
        assert value(a, "tolfarm_task_latency_seconds_count", kind=kind) == n
        assert value(a, "tolfarm_task_latency_seconds_bucket", kind=kind, le="+Inf") == n
        assert value(a, "tolfarm_task_latency_seconds_sum", kind=kind) > 0

    # rays per second: the rays of the last RATE_WINDOW seconds' complete buckets, over the window
    # (a collector whose clock is a bucket later sees every bucket this job wrote)
    class Later:
        def now(self):
            return time.time() + 2 * keys.RATE_BUCKET

    rate = {m.name: m.samples[0].value for m in FarmCollector(r, Later()).collect()}["tolfarm_rays_per_second"]
    assert rate == pytest.approx(rays / keys.RATE_WINDOW)


def test_latency_buckets_and_redis_down_is_503():
    assert latency_bucket(0.0) == 0 and latency_bucket(keys.LATENCY_BUCKETS[0]) == 0
    assert latency_bucket(keys.LATENCY_BUCKETS[-1] + 1) == len(keys.LATENCY_BUCKETS)
    app = create_app(api_settings(f"redis://127.0.0.1:{free_port()}/0"))
    with ThreadServer(app) as srv:
        resp = httpx.get(srv.url + "/metrics", timeout=60)
    assert resp.status_code == 503 and "Redis is unreachable" in resp.json()["detail"]

