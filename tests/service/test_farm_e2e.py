"""End to end: a real redis-server, the API under uvicorn and two worker processes, each its own
process started with the `tolfarm` command line; a job submitted over HTTP is polled to done and its
image compared bit for bit with a direct in-process render of the same samples."""
from __future__ import annotations

import signal
import subprocess
import time

import httpx
import numpy as np
import pytest
from conftest import PYTHON, child_env, free_port, reference_image, stop, wait_for

from service import images


def tolfarm(*args: str) -> subprocess.Popen:
    return subprocess.Popen([PYTHON, "-m", "service", *args], env=child_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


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
                pytest.fail(f"{p.args} exited: {p.stdout.read().decode()[-2000:]}", pytrace=False)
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


def read_exr_bytes(data: bytes, tmp_path) -> np.ndarray:
    path = tmp_path / "img.exr"
    path.write_bytes(data)
    return images.read_exr(path)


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

        listed = c.get("/v1/workers").json()["workers"]
        assert len(listed) == 2 and all(w["state"] in ("idle", "busy") for w in listed)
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
