"""What the API holds after a large output has gone: a finished job's merge is stored after the
response (service.routers.outputs), and while it is, a download starts from it instead of merging
every result again (bench/farm_memory.py, 4096^2: the second image.exr merged again beside the
first's store, then stored it a second time, ~5 GiB held a second after it). Counted by
references and calls, never by time or RSS."""
from __future__ import annotations

import asyncio
import gc
import weakref

import numpy as np
from fastapi import BackgroundTasks

from renderer.accum import SampleSums
from service import keys
from service.assembly import MERGED_FIELDS, pack_result, read_merged
from service.jobs import JobStore
from service.routers import jobs as jobs_router
from service.routers import outputs


def done_job(http, r, scene_doc) -> tuple[JobStore, str, int]:
    resp = http.post("/v1/jobs", json={"scene": scene_doc, "spp": 1, "pilot": {"spp": 1}, "tile_size": 16})
    assert resp.status_code == 201, resp.text
    job_id = resp.json()["id"]
    n = scene_doc["camera"]["width"] * scene_doc["camera"]["height"]
    for i, pixels in enumerate(np.array_split(np.arange(n, dtype=np.int64), 4)):
        s = SampleSums.zeros(pixels.size)
        s.count[:], s.sum_rgb[:], s.mean[:], s.rays[:] = 1, 0.5, 0.5, 3
        r.hset(keys.job_results(job_id), f"p{i}", pack_result(pixels, s, None))
    r.hset(keys.job(job_id), "state", keys.DONE)
    return JobStore(r), job_id, n


def test_a_download_while_the_merge_is_being_stored_starts_from_it(http, r, scene_doc, monkeypatch):
    store, job_id, n = done_job(http, r, scene_doc)
    first = BackgroundTasks()
    sums = outputs.merged_sums(store, store.get(job_id), first)  # merged; its store not yet run
    part = first.tasks[0].args[2]
    assert all(getattr(part, f) is getattr(sums, f) for f in MERGED_FIELDS)  # the same arrays
    full = weakref.ref(sums.sum2_rgb)  # merged, not stored: nothing but the response's needs it
    del sums
    gc.collect()
    assert full() is None  # not held by the task that stores the merge

    def no_merge(*a, **kw):
        raise AssertionError("merged the results again while their merge was being stored")

    monkeypatch.setattr(store, "results", no_merge)
    second = BackgroundTasks()
    assert outputs.merged_sums(store, store.get(job_id), second) is part
    assert not [t for t in second.tasks if t.func is not outputs.release_free_memory]  # stored once
    asyncio.run(first())
    assert read_merged(r, keys.job_image(job_id), n) is not None
    del first, part
    gc.collect()
    assert keys.job_image(job_id) not in outputs._storing  # the registry holds none of it itself


def test_submitting_a_large_job_trims_the_heap_after_its_response(r, redis_url, scene_doc, monkeypatch):
    """Building and storing a 4096^2 job's 16 384 pilot tasks left 1.1 GB of freed heap resident."""
    from conftest import api_settings
    from fastapi import Response

    from service.jobspec import JobSpec

    spec = JobSpec.model_validate({"scene": scene_doc, "spp": 1, "tile_size": 16})
    later = BackgroundTasks()
    jobs_router.create_job(spec, JobStore(r), api_settings(redis_url), Response(), "", later)
    assert [t.func for t in later.tasks] == []  # 32 x 32: not worth a pass over the heap
    monkeypatch.setattr(jobs_router, "TRIM_PIXELS", 32 * 32)  # the scene's size counts as large
    later = BackgroundTasks()
    jobs_router.create_job(spec, JobStore(r), api_settings(redis_url), Response(), "", later)
    assert [t.func for t in later.tasks] == [jobs_router.release_free_memory]


def test_the_merge_stored_after_a_download_expires_with_its_job(http, r, scene_doc):
    """A finished job's keys expire at the end of its retention: its merge, stored after a download
    late in it, goes with them rather than a whole retention later."""
    store, job_id, n = done_job(http, r, scene_doc)
    r.expire(keys.job(job_id), 50)  # the job's record has 50 s left of its retention
    later = BackgroundTasks()
    outputs.merged_sums(store, store.get(job_id), later)
    asyncio.run(later())
    assert read_merged(r, keys.job_image(job_id), n) is not None
    assert 0 < r.ttl(keys.job_image(job_id)) <= 50 < store.queue.retention


def test_a_cancelled_jobs_image_is_refused_without_a_yet(http, r, scene_doc):
    job_id = http.post("/v1/jobs", json={"scene": scene_doc, "spp": 1, "tile_size": 16}).json()["id"]
    assert http.delete(f"/v1/jobs/{job_id}").status_code == 200
    resp = http.get(f"/v1/jobs/{job_id}/image.exr")
    assert resp.status_code == 409
    assert resp.json()["detail"] == f"job {job_id} has no image (state cancelled)"
