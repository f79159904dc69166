"""End to end: a real redis-server, the API under uvicorn and two worker processes, each its own
process started with the `tolfarm` command line; a job submitted over HTTP is polled to done and its
image compared bit for bit with a direct in-process render of the same samples."""
from __future__ import annotations

import dataclasses
import signal
import subprocess
import tempfile
import time

import httpx
import numpy as np
import pytest
from conftest import PYTHON, child_env, free_port, reference_image, small_scene, stop, wait_for

from service import images, keys


def tolfarm(*args: str) -> subprocess.Popen:
    """A farm process whose output goes to a temporary file (read with `output`): a pipe nobody
    reads fills after ~180 of a worker's task log lines and stalls it."""
    log = tempfile.TemporaryFile()
    p = subprocess.Popen([PYTHON, "-m", "service", *args], env=child_env(), stdout=log, stderr=subprocess.STDOUT)
    p.log = log
    return p


def output(p: subprocess.Popen) -> str:
    p.log.seek(0)
    return p.log.read().decode(errors="replace")


@pytest.fixture
def farm(redis_url, r):
    """API and two workers on the session's (flushed) Redis; yields (api url, worker processes)."""
    port = free_port()
    procs = [tolfarm("serve", "--redis", redis_url, "--port", str(port))]
    procs += [tolfarm("worker", "--redis", redis_url, "--concurrency", "1") for _ in range(2)]
    url = f"http://127.0.0.1:{port}"

    def api_up():
        for p in procs:
            if p.poll() is not None:
                pytest.fail(f"{p.args} exited: {output(p)[-2000:]}", pytrace=False)
        try:
            return httpx.get(url + "/readyz", timeout=1).status_code == 200
        except httpx.TransportError:
            return False

    wait_for(api_up, 30, what="the API")
    try:
        yield url, procs[1:]
    finally:
        for p in procs:
            stop(p)
            p.log.close()


def read_exr_bytes(data: bytes, tmp_path) -> np.ndarray:
    path = tmp_path / "img.exr"
    path.write_bytes(data)
    return images.read_exr(path)


def run_job(c: httpx.Client, body: dict, what: str) -> tuple[dict, dict]:
    """Submit a job and poll it to an end; returns (its final status, its urls); asserts done."""
    resp = c.post("/v1/jobs", json=body)
    assert resp.status_code == 201, resp.text
    urls = resp.json()["urls"]
    st = wait_for(lambda: (lambda s: s if s["state"] in ("done", "failed", "cancelled") else None)(
        c.get(urls["self"]).json()), 240, interval=0.1, what=what)
    assert st["state"] == "done", st["error"]
    return st, urls


@pytest.mark.timeout(300)
def test_job_over_http_matches_local_render_bit_for_bit(farm, scene_doc, r, tmp_path):
    url, workers = farm
    spp, pilot_spp, seed = 6, 2, 7
    with httpx.Client(base_url=url, timeout=30) as c:
        resp = c.post("/v1/jobs", json={"scene": scene_doc, "spp": spp, "pilot": {"spp": pilot_spp},
                                        "seed": seed, "tile_size": 8})
        assert resp.status_code == 201, resp.text
        job = resp.json()
        seen_states = set()

        def finished():
            st = c.get(job["urls"]["self"]).json()
            seen_states.add(st["state"])
            return st if st["state"] in ("done", "failed", "cancelled") else None

        st = wait_for(finished, 240, interval=0.2, what="the job to finish")
        assert st["state"] == "done", st["error"]
        assert st["progress"]["pilot"]["tasks_done"] == st["progress"]["pilot"]["tasks_total"] == 16
        final = st["progress"]["final"]
        assert final["tasks_done"] == final["tasks_total"] >= 1 and final["rays_done"] > 0
        assert st["finished"] >= st["started"] >= st["created"]

        ref = reference_image(scene_doc, spp, pilot_spp, seed)
        # float64 sums as committed, merged by the API's own assembly: identical bits
        from service.assembly import image, merge_results
        from service.jobs import JobStore

        merged = merge_results(JobStore(r).results(job["id"]), 32 * 32)
        assert np.array_equal(image(merged.sums, 32, 32), ref)
        assert (merged.sums.count == spp).all()
        # and what a client downloads: the EXR holds exactly the reference's float32 values
        exr = c.get(job["urls"]["image_exr"])
        assert exr.status_code == 200 and exr.headers["x-job-state"] == "done"
        assert np.array_equal(read_exr_bytes(exr.content, tmp_path), ref.astype(np.float32))
        png = c.get(job["urls"]["image_png"])
        assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"
        summary = c.get(job["urls"]["summary"]).json()
        assert summary["samples_per_pixel"] == {"min": spp, "mean": spp, "max": spp}
        assert summary["rays"]["total"] == st["progress"]["pilot"]["rays_done"] + final["rays_done"]
        assert c.get(f"/v1/jobs/{job['id']}/maps/samples.png").status_code == 200

        def both_healthy():
            listed = c.get("/v1/workers").json()["workers"]
            return listed if len(listed) == 2 and all(w["state"] in keys.WORKER_SERVING for w in listed) else None

        # a worker's heartbeat rides on its next take or its heartbeat thread, so the state the
        # last commit left may take a moment to show (CI once saw neither worker idle or busy
        # 0.15 s after the job finished)
        listed = wait_for(both_healthy, 10, interval=0.1, what="both workers to report idle or busy")
        assert sum(w["tiles_done"] for w in listed) == 16 + 1 + final["tasks_total"]

    # SIGTERM: both workers exit cleanly, promptly, and say so in their heartbeat
    t0 = time.monotonic()
    for w in workers:
        w.send_signal(signal.SIGTERM)
    for w in workers:
        assert w.wait(20) == 0
    assert time.monotonic() - t0 < 20
    with httpx.Client(base_url=url) as c:
        assert {w["state"] for w in c.get("/v1/workers").json()["workers"]} == {"stopped"}


@pytest.mark.timeout(300)
def test_a_uniform_job_of_fewer_samples_than_the_default_pilot_renders_them_all_in_its_pilot(farm, r):
    """spp 1..3 without pilot.spp: the uniform pilot pass is min(4, spp), so the job is not refused
    for a pilot the user never set, and the final stage has nothing left to render."""
    url, _ = farm
    from service.assembly import merge_results
    from service.jobs import JobStore

    with httpx.Client(base_url=url, timeout=30) as c:
        for spp in (1, 3):
            st, _ = run_job(c, {"scene": small_scene(8, 8), "spp": spp, "tile_size": 8}, f"an spp {spp} job")
            merged = merge_results(JobStore(r).results(st["id"]), 64)
            assert (merged.sums.count == spp).all() and np.isfinite(merged.sums.sum_rgb).all()


@pytest.mark.timeout(300)
def test_a_small_job_behind_a_big_one_of_the_same_priority_is_done_first(farm, r):
    """Fair share (service.keys.QUEUE_WINDOW_*): a one-task job submitted once a 256-task job of
    the same priority is running waits for one window of its tasks, not all of them. Judged by
    the workers' own commit times (the small job's `finished` against the big one's
    `pilot_finished`), not by polling: first come, first served would finish it after."""
    url, _ = farm
    big = {"scene": small_scene(64, 64), "spp": 4, "tile_size": 4}  # 256 pilot tasks, no final stage
    small = {"scene": small_scene(8, 8), "spp": 1, "tile_size": 8}  # one pilot task
    with httpx.Client(base_url=url, timeout=30) as c:
        resp = c.post("/v1/jobs", json=big)
        assert resp.status_code == 201, resp.text
        big_id = resp.json()["id"]
        wait_for(lambda: int(r.hget(f"tf:job:{big_id}", "pilot_done") or 0) > 0, 60, interval=0.01,
                 what="the big job's first task")
        st, _ = run_job(c, small, "the small job")
        end = wait_for(lambda: (lambda j: j if j["state"] in ("done", "failed", "cancelled") else None)(
            c.get(f"/v1/jobs/{big_id}").json()), 240, interval=0.1, what="the big job")
        assert end["state"] == "done", end
    big_pilot_done = float(r.hget(f"tf:job:{big_id}", "pilot_finished"))
    assert float(r.hget(f"tf:job:{st['id']}", "finished")) < big_pilot_done


@pytest.mark.timeout(300)
def test_tolerance_job_over_http_matches_render_to_tolerance_bit_for_bit(farm, r, tmp_path):
    """A render-to-tolerance job through the farm (pilot tiles, one scheduling task, cost-cut final
    tasks on two workers) gives exactly renderer.local.render_to_tolerance's image."""
    from conftest import small_scene

    from renderer.budget import Tolerance
    from renderer.geometry import compile_scene
    from renderer.job import JobSettings
    from renderer.local import render_to_tolerance
    from renderer.scene import load_scene
    from renderer.tracer import TraceSettings
    from service.assembly import image, merge_results
    from service.jobs import JobStore

    url, _ = farm
    doc, seed = small_scene(48, 48), 1
    body = {"scene": doc, "tolerance": {"mode": "image_relmse", "value": 0.02}, "seed": seed,
            "pilot": {"spp": 8, "rates": [3, 2, 2]}, "tile_size": 16, "task_rays": 50_000}
    job = JobSettings(tolerance=Tolerance(mode="image_relmse", value=0.02), pilot_spp=8, two_round_start_spp=8,
                      pilot_rates=(3, 2, 2), tile=16, task_rays=50_000)  # an explicit pilot.spp: the first round
    scene = load_scene(doc)
    local = render_to_tolerance(compile_scene(scene), job, seed, TraceSettings(max_depth=scene.max_depth),
                                threads=2)
    with httpx.Client(base_url=url, timeout=30) as c:
        resp = c.post("/v1/jobs", json=body)
        assert resp.status_code == 201, resp.text
        urls = resp.json()["urls"]
        seen = []

        def finished():
            st = c.get(urls["self"]).json()
            seen.append(st)
            return st if st["state"] in ("done", "failed", "cancelled") else None

        st = wait_for(finished, 240, interval=0.1, what="the tolerance job to finish")
        assert st["state"] == "done", st["error"]
        assert st["progress"]["pilot"]["tasks_done"] == 9
        final = st["progress"]["final"]
        assert final["tasks_total"] == final["tasks_done"] > 1
        planned = int(np.ceil(local.summary["final_predicted"]["rays"]))
        # two rounds (renderer.reallocate): the plan's rays until the verification task, then the
        # first round's and the top-up's
        cost, v = local.schedule.plan.cost_sample, local.verdict
        rendered = int(np.ceil(np.sum(v.first * cost))) + int(np.ceil(np.sum(v.extra * cost)))
        assert final["rays_predicted"] == rendered
        assert st["predicted_error"] == pytest.approx(local.summary["tolerance"]["predicted_error"], rel=0, abs=0)
        for s in seen:  # once scheduled, the status shows the prediction and an ETA
            if s["state"] == "final":
                assert s["progress"]["final"]["rays_predicted"] in (planned, rendered)
                assert s["eta"] is not None and s["eta"] >= 0

        # the farm's merge (final tasks only, in task order) equals the local one bit for bit
        merged = merge_results(JobStore(r).results(st["id"]), 48 * 48, include_pilot=False)
        assert np.array_equal(image(merged.sums, 48, 48), local.out.image)
        assert np.array_equal(merged.sums.count.reshape(48, 48), local.out.samples)
        exr = c.get(urls["image_exr"])
        assert exr.status_code == 200
        assert np.array_equal(read_exr_bytes(exr.content, tmp_path), local.out.image.astype(np.float32))
        # the finished job's cache (stored after that response) holds what the outputs read, and
        # serves the same image again
        from service.assembly import MERGED_FIELDS
        from service.codec import unpack_arrays

        total = int(r.hget(keys.job(st["id"]), "final_total"))

        def whole_merge():
            pieces = r.hget(keys.job_image(st["id"]), "pieces")
            if pieces is None:
                return None
            a = unpack_arrays(b"".join(r.hmget(keys.job_image(st["id"]), [str(i) for i in range(int(pieces))])))
            return a if a["through"][0] == total else None

        cached = wait_for(whole_merge, 10, what="the whole merge stored")
        assert sorted(cached) == sorted(["through", *(f"sums.{k}" for k in MERGED_FIELDS)])
        assert c.get(urls["image_exr"]).content == exr.content
        err = c.get(f"/v1/jobs/{st['id']}/error.exr")
        assert err.status_code == 200
        assert np.array_equal(read_exr_bytes(err.content, tmp_path)[:, :, 0],
                              local.out.stderr_predicted.astype(np.float32))

        summary = c.get(urls["summary"]).json()
        plan = summary["plan"]
        for k in ("tolerance", "levels", "pilot", "edges", "final_predicted", "final", "clamps", "rates"):
            assert plan[k] == local.summary[k], k
        assert summary["rays"]["total"] == st["progress"]["pilot"]["rays_done"] + final["rays_done"]
        assert final["rays_done"] == local.summary["final"]["rays"]
        for name in ["samples"] + [f"r{i + 1}" for i in range(local.schedule.levels)]:
            png = c.get(f"/v1/jobs/{st['id']}/maps/{name}.png")
            assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n", name

        # a tolerance whose predicted rays exceed the job's ray limit fails at scheduling, naming them
        resp = c.post("/v1/jobs", json={**body, "limits": {"max_rays": 100_000}})
        assert resp.status_code == 201, resp.text
        st = wait_for(lambda: (lambda s: s if s["state"] in ("done", "failed") else None)(
            c.get(resp.json()["urls"]["self"]).json()), 120, interval=0.1, what="the refused job")
        assert st["state"] == "failed" and st["stage"] == "scheduling"
        assert f"predicts {planned} rays" in st["error"] and "max_rays = 100000" in st["error"]


@pytest.mark.timeout(300)
@pytest.mark.parametrize("mode,value", [("image_relmse", 0.02), ("pixel_relative", 0.2), ("pixel_absolute", 0.1)])
def test_a_verification_round_through_the_farm_matches_the_local_one_bit_for_bit(farm, r, mode, value):
    """gap_room under-predicts its error (the pilot misses rare paths through the gap): after the
    final stage the farm's verification task measures it, queues top-up tasks as more final tasks,
    and the image equals renderer.local.render_to_tolerance's, top-up included, bit for bit. Each
    mode renders part of its plan first and sizes the second round from it (image_relmse by
    renderer.reallocate.reallocate, pixel_relative by resize_pixels, pixel_absolute by one factor
    measured on its first 0.7 of the plan, renderer.job.check)."""
    from conftest import example_doc

    from renderer.budget import Tolerance
    from renderer.geometry import compile_scene
    from renderer.job import JobSettings, two_rounds
    from renderer.local import render_to_tolerance
    from renderer.scene import load_scene
    from renderer.tracer import TraceSettings
    from service.assembly import merge_results
    from service.jobs import JobStore

    url, _ = farm
    doc, seed = example_doc("gap_room", 24), 1
    scene = load_scene(doc)
    job = JobSettings(tolerance=Tolerance(mode=mode, value=value), tile=16, task_rays=50_000)
    local = render_to_tolerance(compile_scene(scene), job, seed, TraceSettings(max_depth=scene.max_depth))
    assert local.verdict.samples > 0  # the scene this test needs: one the round tops up
    assert two_rounds(local.schedule.plan, job)
    body = {"scene": doc, "tolerance": {"mode": mode, "value": value}, "seed": seed,
            "tile_size": 16, "task_rays": 50_000}
    with httpx.Client(base_url=url, timeout=30) as c:
        st, urls = run_job(c, body, "the verified job")
        merged = merge_results(JobStore(r).results(st["id"]), 24 * 24, include_pilot=False)
        assert np.array_equal(merged.sums.count.reshape(24, 24), local.out.samples)
        assert np.array_equal(merged.sums.image().reshape(24, 24, 3), local.out.image)
        final = st["progress"]["final"]
        assert final["tasks_done"] == final["tasks_total"]
        assert final["rays_done"] == local.summary["final"]["rays"]
        summary = c.get(urls["summary"]).json()
        assert summary["verify"] == {**local.verdict.summary(), "skipped_for": None}

        # switched off in the spec: no round, the plan's samples only
        resp = c.post("/v1/jobs", json={**body, "tolerance": {**body["tolerance"], "verify": False}})
        off = wait_for(lambda: (lambda s: s if s["state"] in ("done", "failed") else None)(
            c.get(resp.json()["urls"]["self"]).json()), 240, interval=0.1, what="the unverified job")
        assert off["state"] == "done"
        merged = merge_results(JobStore(r).results(off["id"]), 24 * 24, include_pilot=False)
        # (its own plan: one round, so its pilot starts at pilot_spp, renderer.pilot_rounds.first_pilot_spp)
        job_off = dataclasses.replace(job, verify=dataclasses.replace(job.verify, enabled=False))
        local_off = render_to_tolerance(compile_scene(scene), job_off, seed, TraceSettings(max_depth=scene.max_depth))
        assert np.array_equal(merged.sums.count, local_off.schedule.plan.N)
        assert "verify" not in c.get(resp.json()["urls"]["summary"]).json()


@pytest.mark.timeout(300)
def test_an_adaptive_pilot_through_the_farm_matches_the_local_one_bit_for_bit(farm, r):
    """A pilot that sees too few hits grows in rounds (renderer.pilot_rounds.more_pilot): the farm's
    scheduling task queues each further round as more pilot tasks (p<n>), the last commit of a
    round queues the scheduling task again (s, s1, s2), and the image, the plan and its summary
    equal renderer.local.render_to_tolerance's bit for bit. The farm has no switch for pure path
    tracing (hard case 2's rare event), so the small pilot here comes from a tiny image: a 5 x 5
    Cornell box at 2 samples per pixel sees fewer than the 64 hits wanted, and needs three rounds."""
    from conftest import small_scene

    from renderer.budget import Tolerance
    from renderer.geometry import compile_scene
    from renderer.job import JobSettings
    from renderer.local import render_to_tolerance
    from renderer.scene import load_scene
    from renderer.tracer import TraceSettings
    from service.assembly import merge_results
    from service.jobs import JobStore

    url, _ = farm
    doc, seed = small_scene(5, 5), 1
    scene = load_scene(doc)
    job = JobSettings(tolerance=Tolerance(mode="image_relmse", value=0.02), pilot_spp=2, tile=4,
                      task_rays=50_000)
    local = render_to_tolerance(compile_scene(scene), job, seed, TraceSettings(max_depth=scene.max_depth))
    assert local.schedule.pilot_rounds == 3 and local.summary["pilot"]["spp"] == 8  # the case tested
    body = {"scene": doc, "tolerance": {"mode": "image_relmse", "value": 0.02}, "seed": seed,
            "pilot": {"spp": 2}, "tile_size": 4, "task_rays": 50_000}
    with httpx.Client(base_url=url, timeout=30) as c:
        st, urls = run_job(c, body, "the adaptive-pilot job")
        assert st["progress"]["pilot"]["tasks_done"] == st["progress"]["pilot"]["tasks_total"] == 3 * 4
        assert st["progress"]["pilot"]["rays_done"] == local.summary["pilot"]["rays"]
        results = JobStore(r).results(st["id"])
        assert sorted(k for k, _ in results if k.startswith("p")) == sorted(f"p{i}" for i in range(12))
        merged = merge_results(results, 25, include_pilot=False)
        assert np.array_equal(merged.sums.count.reshape(5, 5), local.out.samples)
        assert np.array_equal(merged.sums.image().reshape(5, 5, 3), local.out.image)
        tries = r.hgetall(keys.job_tries(st["id"]))
        assert {k for k in tries if k.startswith(b"s")} == {b"s", b"s1", b"s2"}
        plan = c.get(urls["summary"]).json()["plan"]
        for k in ("tolerance", "levels", "pilot", "final_predicted", "clamps", "rates"):
            assert plan[k] == local.summary[k], k


@pytest.mark.timeout(300)
@pytest.mark.parametrize("name,value,kept", [("cornell", 1e-2, True), ("cornell", 1e-3, False),
                                             ("mountain_low", 2e-3, True)])
def test_a_sparse_pilot_through_the_farm_matches_the_local_one_bit_for_bit(farm, r, name, value, kept):
    """An image_relmse job on a 64^2 image starts with the sparse round (renderer.sparse_pilot):
    kept where the final stage is small (the plan is made on 2 x 2 blocks by the farm's scheduling
    task as by the local renderer), completed to the plain pilot in a second pilot round where
    it dwarfs it; either way the image, the plan and its summary equal the local render's. Where
    it is kept the plan pools V_0 by the blocks' geometric classes (renderer.sparse_pilot.
    corner_classes), which the farm's scheduling task computes from the scene as the local
    renderer does (worker.handlers.plan_geometry): the same plan without them differs.

    The Cornell box takes the brute-force backend, the low mountain Embree's packets: there the
    farm's pilot once took 7752 rays against the local render's 7720 in the test process: whether
    a BVH held triangles 0-2 depended on the process's allocation history (an index buffer copied
    from freed memory, tests/renderer/test_accel.py)."""
    from conftest import example_doc

    from renderer.budget import Tolerance
    from renderer.geometry import compile_scene
    from renderer.job import JobSettings
    from renderer.local import render_to_tolerance
    from renderer.scene import load_scene
    from renderer.tracer import TraceSettings
    from service.assembly import merge_results
    from service.jobs import JobStore

    url, _ = farm
    doc, seed = example_doc(name, 64), 3
    scene = load_scene(doc)
    job = JobSettings(tolerance=Tolerance(mode="image_relmse", value=value), tile=16, task_rays=50_000)
    local = render_to_tolerance(compile_scene(scene), job, seed, TraceSettings(max_depth=scene.max_depth))
    assert local.summary["pilot"]["sparse"] == kept  # the case tested
    if kept:  # the plan rests on the blocks' classes (renderer.job.block_classes): one without them differs
        plain = JobSettings(tolerance=job.tolerance, tile=16, task_rays=50_000, class_pooling=False)
        off = render_to_tolerance(compile_scene(scene), plain, seed, TraceSettings(max_depth=scene.max_depth))
        assert off.summary["final_predicted"] != local.summary["final_predicted"]
    body = {"scene": doc, "tolerance": {"mode": "image_relmse", "value": value}, "seed": seed,
            "tile_size": 16, "task_rays": 50_000}
    with httpx.Client(base_url=url, timeout=30) as c:
        st, urls = run_job(c, body, "the sparse-pilot job")
        assert st["progress"]["pilot"]["rays_done"] == local.summary["pilot"]["rays"]
        merged = merge_results(JobStore(r).results(st["id"]), 64 * 64, include_pilot=False)
        assert np.array_equal(merged.sums.count.reshape(64, 64), local.out.samples)
        assert np.array_equal(merged.sums.image().reshape(64, 64, 3), local.out.image)
        plan = c.get(urls["summary"]).json()["plan"]
        for k in ("tolerance", "levels", "pilot", "final_predicted", "clamps", "rates"):
            assert plan[k] == local.summary[k], k
