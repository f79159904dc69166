"""The REST API over HTTP (uvicorn + httpx) on a real Redis, without workers: validation, the job
resource's life cycle as far as the API drives it, paging, and 503 while Redis is down."""
from __future__ import annotations

import json

import httpx
import pytest
from conftest import ThreadServer, api_settings, free_port

from service import keys


def job_body(scene_doc, **kw):
    body = {"scene": scene_doc, "spp": 4, "pilot": {"spp": 2}, "tile_size": 16}
    body.update(kw)
    return body


def locs(resp) -> list[list]:
    return [e["loc"] for e in resp.json()["detail"]]


def test_health_and_ready(http):
    assert http.get("/healthz").json() == {"status": "ok"}
    ready = http.get("/readyz")
    assert ready.status_code == 200 and ready.json()["status"] == "ready"
    assert "/v1/jobs" in http.get("/openapi.json").json()["paths"]
    assert http.get("/docs").status_code == 200


def test_scene_upload_is_content_addressed(http, scene_doc):
    a = http.post("/v1/scenes", json=scene_doc)
    b = http.post("/v1/scenes", json=scene_doc)
    assert a.status_code == b.status_code == 201
    assert a.json()["id"] == b.json()["id"] and len(a.json()["id"]) == 64
    assert a.json()["width"] == 32 and a.headers["location"] == a.json()["url"]
    got = http.get(a.json()["url"])
    assert got.status_code == 200 and got.json()["camera"]["width"] == 32
    assert http.get("/v1/scenes/" + "f" * 64).status_code == 404


def test_bad_scene_names_the_field(http, scene_doc):
    scene_doc["materials"]["white"]["albedo"] = [1.5, 0.2, 0.2]
    scene_doc["camera"]["width"] = 0
    resp = http.post("/v1/scenes", json=scene_doc)
    assert resp.status_code == 422
    paths = [".".join(map(str, loc)) for loc in locs(resp)]
    assert any("materials.white.albedo" in p for p in paths), paths
    assert any("camera.width" in p for p in paths), paths
    resp = http.post("/v1/jobs", json=job_body(scene_doc))
    assert resp.status_code == 422 and locs(resp)[0][:2] == ["body", "scene"]


@pytest.mark.parametrize("change, field", [
    ({"spp": None}, "body"),  # neither spp nor tolerance
    ({"tolerance": {"mode": "pixel_absolute", "value": 0.1}}, "body"),  # both
    ({"bogus": 1}, "bogus"),
    ({"spp": "many"}, "spp"),
    ({"spp": 0}, "spp"),
    ({"seed": -1}, "seed"),
    ({"priority": 10}, "priority"),
    ({"tile_size": 2}, "tile_size"),
    ({"pilot": {"spp": 0}}, "spp"),
    ({"spp": 1, "pilot": {"spp": 2}}, "body"),  # spp below the pilot's
    ({"limits": {"max_rays": 10}}, "max_rays"),  # 32*32*4 rays at the very least
    ({"pilot": {"spp": 2, "rates": [3, 2]}}, "body"),  # pilot rates: tolerance jobs only
    ({"task_rays": 1e5}, "body"),  # tolerance jobs only
    ({"spp": None, "tolerance": {"mode": "image_relmse", "value": 0.0}}, "value"),
    ({"spp": None, "tolerance": {"mode": "image_relmse", "value": 0.1}, "pilot": {"spp": 1}}, "body"),
    ({"spp": None, "tolerance": {"mode": "image_relmse", "value": 0.1}, "pilot": {"rates": [1]}}, "body"),
])
def test_bad_job_is_422_naming_the_field(http, scene_doc, change, field):
    body = job_body(scene_doc)
    for k, v in change.items():
        if v is None:
            body.pop(k)
        else:
            body[k] = v
    resp = http.post("/v1/jobs", json=body)
    assert resp.status_code == 422, resp.text
    assert any(loc[-1] == field or (field == "body" and loc[0] == "body") for loc in locs(resp)), resp.text


def test_nan_and_unknown_mode_and_missing_scene_id(http, scene_doc):
    raw = json.dumps(job_body(scene_doc)).replace('"spp": 4', '"spp": NaN')
    resp = http.post("/v1/jobs", content=raw, headers={"content-type": "application/json"})
    assert resp.status_code == 422 and ["body", "spp"] in locs(resp)
    body = {"scene_id": "a" * 64, "tolerance": {"mode": "psnr", "value": 1.0}}
    resp = http.post("/v1/jobs", json=body)
    assert resp.status_code == 422 and ["body", "tolerance", "mode"] in locs(resp)
    resp = http.post("/v1/jobs", json={"scene_id": "a" * 64, "spp": 4})
    assert resp.status_code == 422 and locs(resp) == [["body", "scene_id"]]
    resp = http.post("/v1/jobs", content=b"{not json", headers={"content-type": "application/json"})
    assert resp.status_code == 422


def test_body_over_the_limit_is_413(http):
    resp = http.post("/v1/scenes", content=b"[" + b"0," * (1 << 20) + b"0]",
                     headers={"content-type": "application/json"})
    assert resp.status_code == 413 and "limit" in resp.json()["detail"]


def test_job_life_cycle_without_workers(http, scene_doc):
    resp = http.post("/v1/jobs", json=job_body(scene_doc, priority=7, seed=11))
    assert resp.status_code == 201, resp.text
    job = resp.json()
    assert job["state"] == "queued" and resp.headers["location"] == job["urls"]["self"]
    st = http.get(job["urls"]["self"]).json()
    assert st["progress"]["pilot"] == {"tasks_done": 0, "tasks_total": 4, "rays_done": 0,
                                       "rays_predicted": None}
    assert st["priority"] == 7 and st["spec"]["seed"] == 11 and st["spec"]["scene"] is None
    img = http.get(job["urls"]["image_png"])
    assert img.status_code == 409 and img.json()["state"] == "queued"
    assert http.post(job["urls"]["retry"]).status_code == 409
    cancel = http.delete(job["urls"]["self"])
    assert cancel.status_code == 200 and cancel.json()["state"] == "cancelled"
    again = http.delete(job["urls"]["self"])
    assert again.status_code == 409 and again.json()["state"] == "cancelled"
    assert http.get("/v1/jobs/" + "0" * 32).status_code == 404
    assert http.delete("/v1/jobs/" + "0" * 32).status_code == 404


def test_an_expired_job_is_a_404_that_says_how_long_finished_jobs_are_kept(http, scene_doc, r):
    """A user back for a job whose retention has passed read 'no job X', as for a mistyped id.
    Every 404 of a job id says the farm's retention (the same words for a job never made and
    another token's, so ids still cannot be probed)."""
    from service.auth import span
    job = http.post("/v1/jobs", json=job_body(scene_doc, seed=3)).json()
    assert http.delete(job["urls"]["self"]).json()["state"] == "cancelled"
    r.delete(*keys.job_keys(job["id"]))  # what its retention's expiry does
    kept = f"(a finished job is kept {span(keys.RETENTION)} after it ends)"
    assert span(keys.RETENTION) == "7 days"
    for method, path in [("GET", ""), ("GET", "/image.exr"), ("GET", "/summary.json"), ("DELETE", ""),
                         ("POST", "/retry")]:
        resp = http.request(method, job["urls"]["self"] + path)
        assert resp.status_code == 404 and resp.json()["detail"] == f"no job {job['id']} {kept}", (path, resp.text)
    assert http.get("/v1/jobs/" + "0" * 32).json()["detail"] == f"no job {'0' * 32} {kept}"
    assert [span(s) for s in (3600, 5400, 60, 1, 86400 * 30)] == ["1 hour", "1.5 hours", "1 minute", "1 s",
                                                                   "30 days"]


def test_list_pages_and_filters(http, scene_doc):
    sid = http.post("/v1/scenes", json=scene_doc).json()["id"]
    ids = [http.post("/v1/jobs", json={"scene_id": sid, "spp": 2, "pilot": {"spp": 1}}).json()["id"]
           for _ in range(3)]
    http.delete(f"/v1/jobs/{ids[0]}")
    page = http.get("/v1/jobs", params={"limit": 2}).json()
    assert page["total"] == 3 and [j["id"] for j in page["jobs"]] == ids[::-1][:2]
    rest = http.get("/v1/jobs", params={"limit": 2, "offset": 2}).json()
    assert [j["id"] for j in rest["jobs"]] == [ids[0]]
    queued = http.get("/v1/jobs", params={"state": "queued"}).json()
    assert queued["total"] == 2 and {j["id"] for j in queued["jobs"]} == set(ids[1:])
    bad = http.get("/v1/jobs", params={"state": "sleeping"})
    assert bad.status_code == 422 and locs(bad) == [["query", "state"]]
    assert http.get("/v1/workers").json() == {"workers": []}


def test_redis_down_is_503_with_a_clear_body():
    """An API whose Redis is not there: health answers, everything else is a 503 JSON."""
    from service.app import create_app

    url = f"redis://:secret@127.0.0.1:{free_port()}/0"
    with ThreadServer(create_app(api_settings(url))) as srv, httpx.Client(base_url=srv.url) as c:
        assert c.get("/healthz").status_code == 200
        ready = c.get("/readyz")
        assert ready.status_code == 503 and "unreachable" in ready.json()["detail"]
        for resp in (c.get("/v1/jobs/abc"), c.get("/v1/jobs"), c.post("/v1/jobs", json={
                "scene_id": "a" * 64, "spp": 1, "pilot": {"spp": 1}}), c.get("/v1/workers")):
            assert resp.status_code == 503, resp.text
            body = resp.json()
            assert "Redis is unreachable" in body["detail"] and "secret" not in json.dumps(body)
            assert body["redis"].startswith("redis://:***@")


def test_tolerance_job_is_accepted_and_queues_the_renderer_pilot(http, scene_doc, r):
    from renderer.job import JobSettings
    from service import keys
    from service.scheduling import TaskSpec

    body = {"scene": scene_doc, "tolerance": {"mode": "image_relmse", "value": 0.01}, "seed": 1,
            "pilot": {"spp": 6, "rates": [3, 2]}, "tile_size": 16}
    resp = http.post("/v1/jobs", json=body)
    assert resp.status_code == 201, resp.text
    st = http.get(resp.json()["urls"]["self"]).json()
    assert st["progress"]["pilot"]["tasks_total"] == 4 and st["eta"] is None
    assert st["spec"]["tolerance"] == {"mode": "image_relmse", "value": 0.01, "floor": None, "verify": True}
    assert st["spec"]["limits"] == {"max_rays": 10**13, "max_spp": 1 << 20, "max_tasks": 200_000}  # the farm's caps, for scheduling
    task = TaskSpec.unpack(r.hget(keys.job_tasks(st["id"]), "p0"))
    assert (task.sample_count == 6).all() and task.rates.shape == (256, 2) and (task.rates[:, 0] == 3).all()
    # defaults: the renderer's pilot (JobSettings), not the uniform jobs' 4 samples
    resp = http.post("/v1/jobs", json={"scene": scene_doc, "tolerance": {"mode": "pixel_relative", "value": 0.1}})
    assert resp.status_code == 201, resp.text
    task = TaskSpec.unpack(r.hget(keys.job_tasks(resp.json()["id"]), "p0"))
    d = JobSettings.__dataclass_fields__
    assert (task.sample_count == d["pilot_spp"].default).all()
    assert task.rates.shape[1] == len(d["pilot_rates"].default)
    assert http.get(f"/v1/jobs/{resp.json()['id']}/error.exr").status_code == 409


def test_a_tolerance_jobs_image_is_its_pilot_until_a_final_task_commits_then_the_final_alone(http, scene_doc, r,
                                                                                           tmp_path):
    """While only pilot results exist the image is their preview; once a final result is
    committed the image is the final results' alone (the pilot's samples would bias it, and
    their results are not even read: JobStore.results(job, "f"))."""
    import numpy as np

    from renderer.accum import PilotSums, SampleSums
    from service import images, keys
    from service.assembly import pack_result

    body = {"scene": scene_doc, "tolerance": {"mode": "image_relmse", "value": 0.01}, "seed": 1,
            "pilot": {"spp": 2, "rates": [2, 2]}, "tile_size": 16}
    resp = http.post("/v1/jobs", json=body)
    assert resp.status_code == 201, resp.text
    job = resp.json()
    assert http.get(job["urls"]["image_exr"]).status_code == 409  # nothing committed yet

    def exr():
        got = http.get(job["urls"]["image_exr"])
        assert got.status_code == 200, got.text
        (tmp_path / "i.exr").write_bytes(got.content)
        return images.read_exr(tmp_path / "i.exr").reshape(-1, 3)

    def sums(pixels, value):
        s = SampleSums.zeros(pixels.size)
        s.count[:], s.sum_rgb[:], s.mean[:] = 2, 2 * value, value
        return s

    # results as the commit script stores them (one hash field per task id)
    p0 = np.arange(16, dtype=np.int64)  # a few of its pixels: enough for the preview
    r.hset(keys.job_results(job["id"]), "p0", pack_result(p0, sums(p0, 0.25), PilotSums.zeros(p0.size, 2)))
    img = exr()
    assert np.allclose(img[p0], 0.25) and not img[16:].any()  # the pilot's preview
    f0 = np.arange(8, 24, dtype=np.int64)
    r.hset(keys.job_results(job["id"]), "f0", pack_result(f0, sums(f0, 0.75), None))
    img = exr()
    assert np.allclose(img[f0], 0.75) and not img[:8].any() and not img[24:].any()  # the final alone


def test_a_retry_is_refused_with_507_where_a_new_job_would_be(http, r, scene_doc):
    """A retried job reserves its memory again (service.capacity): past the headroom it is the
    submission's 507, nothing changes, and with room again the retry goes through."""
    from service import keys
    from worker.queue import Queue

    q = Queue(r, "w")
    q.ensure_groups()
    failed = http.post("/v1/jobs", json=job_body(scene_doc)).json()["id"]
    d = q.take(block_ms=0)
    assert d.job_id == failed and q.start(d)[1] == 1
    assert q.fail(d, "boom", dead=True) == "dead"
    assert int(r.get(keys.MEM_RESERVED)) == 0
    r.config_set("maxmemory-policy", "noeviction")
    r.config_set("maxmemory", int(r.info("memory")["used_memory"]) + 2**20)  # under the job's 4 MiB
    try:
        retry = http.post(f"/v1/jobs/{failed}/retry")
        assert retry.status_code == 507, retry.text
        assert "Redis is nearly full" in retry.json()["detail"]
        assert http.get(f"/v1/jobs/{failed}").json()["state"] == "failed"
        assert int(r.get(keys.MEM_RESERVED)) == 0
    finally:
        r.config_set("maxmemory", 0)
    again = http.post(f"/v1/jobs/{failed}/retry")
    assert again.status_code == 200 and again.json()["state"] == "pilot"
    assert int(r.get(keys.MEM_RESERVED)) > 0


def test_a_body_that_stops_arriving_is_408_not_a_held_connection(redis_url):
    """Content-Length 1000 and 10 bytes sent: the API waited for the rest until the client gave
    up, holding the connection and its handler (uvicorn has no body-read timeout). Now a body
    that stops for Settings.body_stall_s is answered 408, and a whole body still gets through."""
    import socket
    import time as clock

    from service.app import create_app

    with ThreadServer(create_app(api_settings(redis_url, body_stall_s=0.5))) as srv:
        with socket.create_connection(("127.0.0.1", srv.port), timeout=10) as s:
            s.sendall(b"POST /v1/scenes HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                      b"Content-Length: 1000\r\n\r\n[1, 2, 3,")
            t0 = clock.monotonic()
            reply = b""
            while b"\r\n\r\n" not in reply or not reply.rstrip().endswith(b"}"):
                chunk = s.recv(65536)
                if not chunk:
                    break
                reply += chunk
            waited = clock.monotonic() - t0
        assert reply.startswith(b"HTTP/1.1 408"), reply[:200]
        assert b"the request body stopped arriving: 9 bytes, then nothing for 0.5 s" in reply, reply
        assert 0.4 < waited < 5, waited
        resp = httpx.post(srv.url + "/v1/scenes", content=b"[1, 2]", headers={"content-type": "application/json"})
        assert resp.status_code == 422  # read whole, then judged as a scene
