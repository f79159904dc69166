"""A job's outputs: the image (PNG, EXR; a preview while it runs), the error map, sampling maps and
the summary. Assembled from the committed task results in canonical order (service/assembly.py),
starting from the merged sums kept in Redis (service.assembly.write_merged): a finished job's are
not merged again, and a tolerance job's first round is merged once, by its verification task."""
from __future__ import annotations

import json
import re
import weakref

import numpy as np
from fastapi import APIRouter, BackgroundTasks, Response
from pydantic import BaseModel, ConfigDict, Field

from renderer.accum import SampleSums
from renderer.job import predicted_error_map, predicted_stderr
from service import images, keys
from service.heap import TRIM_PIXELS, release_free_memory
from service.assembly import image, merge_results, merged_part, read_merged, stderr_map, write_merged
from service.codec import CodecError, unpack_arrays
from service.deps import StoreDep
from service.auth import PROTECTED, Owner
from service.errors import ApiError, responses
from service.jobs import Job, JobStore
from service.jobspec import JobSpec
from service.scheduling import stored_check
from service.routers.jobs import get_job

router = APIRouter(prefix="/v1/jobs", tags=["outputs"], **PROTECTED)

NOT_YET = responses(404, 409)  # 409: the job has no result yet (its state is in the body)


def binary(media_type: str, what: str) -> dict:
    """NOT_YET with the 200's media type: a response_class=Response route declared its 200 with no
    content at all, so a client generated from /openapi.json read the image routes as bodiless."""
    return {200: {"content": {media_type: {"schema": {"type": "string", "format": "binary"}}},
                  "description": what}, **NOT_YET}
MAPS = ("samples", "rays")  # per-pixel maps always available; rate maps r1, r2, ... need a plan

# A finished job's merge while it is being stored after its response (keys.job_image -> its
# merged_part, alive as long as the task storing it): a download meanwhile starts from it. Storing
# a 4096^2 job's takes ~5 s, and bench/farm_memory.py's second image.exr, asked for at once,
# merged every result again beside it (11 s; the API's peak 6.9 GiB) and stored it a second time,
# ~4-5 GiB held for seconds after its response.
_storing: weakref.WeakValueDictionary[str, SampleSums] = weakref.WeakValueDictionary()


def merged_sums(store: JobStore, job: Job, later: BackgroundTasks) -> SampleSums:
    """The image's accumulators, (P,) rows (service.assembly.MERGED_FIELDS, once stored); 409 if
    no task has been committed yet. They start from the merge stored under keys.job_image: a
    finished job's whole one, or a tolerance job's first final round, the verification task's
    (then only the top-up's results are read and merged after it). A finished job's whole merge
    is stored once the response has gone (`later`): packing and storing its 56 bytes a pixel took
    ~0.2-0.7 s of the first image.exr of a 1024^2 job, which does not need it."""
    n = job.get("width") * job.get("height")
    sums = _merged_sums(store, job, later, n)
    if n >= TRIM_PIXELS:  # after the response (and the merge's storing), its arrays freed: service.heap
        later.add_task(release_free_memory)
    return sums


def _merged_sums(store: JobStore, job: Job, later: BackgroundTasks, n: int) -> SampleSums:
    cache_key = keys.job_image(job.id)
    tolerance = job.spec.tolerance is not None
    stored = None
    if job.state == keys.DONE and (pending := _storing.get(cache_key)) is not None:
        return pending
    if job.state == keys.DONE or (tolerance and job.state != keys.CANCELLED):
        stored = read_merged(store.r, cache_key, n)
    if stored is not None and not tolerance:
        return stored[0]  # a uniform job's is written once it is done, with every result
    through = stored[1] if stored is not None else 0
    # a tolerance job's image is its final tasks' alone (the pilot would bias it): their results
    # only, unless it is still in its pilot, whose samples are then the preview
    results = store.results(job.id, "f", since=through) if tolerance else store.results(job.id)
    if stored is not None and not results:
        return stored[0]
    preview = tolerance and not results and stored is None
    if preview:
        results = store.results(job.id)
    if not results:
        yet = "" if job.state == keys.CANCELLED else " yet"  # a failed job's may, once retried
        raise ApiError(409, f"job {job.id} has no image{yet} (state {job.state})", state=job.state)
    try:
        merged = merge_results(results, n, include_pilot=not tolerance or preview, pilot=False,
                               into=None if stored is None else stored[0])
    except CodecError as exc:
        raise ApiError(500, f"a stored result of job {job.id} is corrupt: {exc}") from None
    if job.state == keys.DONE:  # the task holds only what it stores: 56 of the 136 bytes a pixel
        part = _storing[cache_key] = merged_part(merged.sums)
        later.add_task(write_merged, store.r, cache_key, part, through + merged.tasks, _job_ttl(store, job.id))
    return merged.sums


def _job_ttl(store: JobStore, job_id: str) -> int:
    """Seconds the finished job's keys have left (its merge, stored after a download, expires with
    it: with the full retention it outlived the job by up to another retention, a QA sweep)."""
    ttl = store.r.ttl(keys.job(job_id))
    return ttl if ttl > 0 else store.queue.retention


def _image(store: JobStore, job_id: str, owner: str, later: BackgroundTasks) -> tuple[Job, np.ndarray]:
    job = get_job(store, job_id, owner)
    return job, image(merged_sums(store, job, later), job.get("width"), job.get("height"))


def _headers(job: Job) -> dict[str, str]:
    # A preview changes while the job runs; a finished image never does.
    cache = "max-age=86400, immutable" if job.state == keys.DONE else "no-store"
    return {"Cache-Control": cache, "X-Job-State": job.state}


@router.get("/{job_id}/image.png",
            responses=binary("image/png", "the image (sRGB, 8 bits; a preview while the job runs)"),
            response_class=Response)
def image_png(job_id: str, store: StoreDep, owner: Owner, later: BackgroundTasks):
    job, img = _image(store, job_id, owner, later)
    return Response(images.png_bytes(img), media_type="image/png", headers=_headers(job))


@router.get("/{job_id}/image.exr",
            responses=binary("image/x-exr", "the image (linear RGB, float32; a preview while the job runs)"),
            response_class=Response)
def image_exr(job_id: str, store: StoreDep, owner: Owner, later: BackgroundTasks):
    job, img = _image(store, job_id, owner, later)
    return Response(images.exr_bytes(img), media_type="image/x-exr", headers=_headers(job))


def _before_plan(job_id: str, job, what: str, when: str = "") -> ApiError:
    """The answer for what a tolerance job's plan makes (`what`) asked before there is one: 404
    where it will never come (the job ended before its plan: a failed job's said its rates were
    chosen when its pilot was done, which it was), 409 only while the plan may still come."""
    if job.state in keys.TERMINAL:
        return ApiError(404, f"job {job_id} has no {what}: it ended ({job.state}) before its plan was made")
    return ApiError(409, f"job {job_id} has no {what} yet (state {job.state}{when})", state=job.state)


@router.get("/{job_id}/error.exr",
            responses=binary("image/x-exr", "standard error per pixel (in R, G and B)"),
            response_class=Response)
def error_exr(job_id: str, store: StoreDep, owner: Owner, later: BackgroundTasks):
    """Standard error of each pixel's mean (scalar, written to R, G and B): for tolerance jobs the
    plan's predicted one once scheduled, at the samples each pixel got once the job is done
    (renderer.job.predicted_error_map, as the local renderer writes it); for uniform jobs the
    measured one."""
    job = get_job(store, job_id, owner)
    w, h = job.get("width"), job.get("height")
    plan = store.plan(job_id) if job.spec.tolerance is not None else {}
    if job.spec.tolerance is not None and "var_pixel" not in plan:
        raise _before_plan(job_id, job, "predicted error map")
    stored = stored_check(plan) if job.state == keys.DONE and "var_pixel" in plan else None
    if stored is not None:
        sums = merged_sums(store, job, later)
        err = predicted_error_map(sums, *stored, job.spec.job_settings(), w, h).reshape(h, w)
    elif "var_pixel" in plan:
        var = np.maximum(unpack_arrays(plan["var_pixel"])["var_pixel"], 0.0)
        if job.state == keys.DONE:  # a plan hash stored by an older worker
            N = unpack_arrays(plan["samples"])["samples"]
            err = predicted_stderr(var, N, merged_sums(store, job, later).count).reshape(h, w)
        else:
            err = np.sqrt(var).reshape(h, w)
    else:
        err = stderr_map(merged_sums(store, job, later), w, h)
    return Response(images.exr_bytes(np.repeat(err[:, :, None], 3, axis=2)), media_type="image/x-exr",
                    headers=_headers(job))


@router.get("/{job_id}/maps/{name}.png", responses=binary("image/png", "the map, false colour"),
            response_class=Response)
def map_png(job_id: str, name: str, store: StoreDep, owner: Owner, later: BackgroundTasks):
    """samples: camera samples per pixel; rays: rays per pixel; r1, r2, ...: the plan's rates
    (red splitting, blue roulette)."""
    job = get_job(store, job_id, owner)
    w, h = job.get("width"), job.get("height")
    if name in MAPS:
        sums = merged_sums(store, job, later)
        values = (sums.count if name == "samples" else sums.rays).reshape(h, w).astype(np.float64)
        return Response(images.count_map_png(values), media_type="image/png", headers=_headers(job))
    plan = store.plan(job_id)
    # ASCII digits, at most 9: str.isdigit() took "r²" (which int() refuses) and 5000 digits (over
    # int()'s limit), both 500s (a bad-input sweep, session 33)
    level = int(name[1:]) if re.fullmatch(r"r[0-9]{1,9}", name) else 0
    if level < 1:
        raise ApiError(404, f"no map {name!r}: maps are {', '.join(MAPS)}, r1, r2, ...")
    if "rates" not in plan:
        if job.spec.tolerance is None:  # 404: a uniform job's answered 409, as if to ask again later
            raise ApiError(404, f"job {job_id} has no rate maps: it is a uniform job (rate 1 at every level)")
        raise _before_plan(job_id, job, "rate maps", "; the rates are chosen when the pilot is done")
    rates = unpack_arrays(plan["rates"])["rates"]
    if level > rates.shape[1]:
        raise ApiError(404, f"no map {name!r}: the plan has {rates.shape[1]} rate levels")
    return Response(images.rate_map_png(rates[:, level - 1].reshape(h, w)), media_type="image/png",
                    headers=_headers(job))


class _Figures(BaseModel):
    model_config = ConfigDict(extra="allow")


class SamplesPerPixel(_Figures):
    min: int
    mean: float
    max: int


class SummaryRays(_Figures):
    pilot: int
    final: int
    final_predicted: int | None = Field(description="the plan's prediction; 0 for spp jobs, null before the plan")
    total: int


class SummaryTasks(_Figures):
    pilot: int | None
    final: int | None = Field(description="null until the final stage is planned")


class StageSeconds(_Figures):
    queued: float | None
    pilot: float | None
    scheduling: float | None
    final: float | None = Field(description="the final stage, its verification round included")
    total: float | None


class MeasuredStderr(_Figures):
    mean: float
    max: float


class Summary(BaseModel):
    """Documents the 200 only (no response_model): the body is built as a dict, and `plan` and
    `verify` are renderer.job.summary's and renderer.verify's, which grow with the renderer."""
    model_config = ConfigDict(extra="allow")
    id: str
    state: str
    width: int = Field(description="pixels")
    height: int = Field(description="pixels")
    samples_per_pixel: SamplesPerPixel = Field(description="camera samples per pixel over the image")
    rays: SummaryRays
    tasks: SummaryTasks
    seconds: StageSeconds = Field(description="wall seconds per stage; null for a stage not reached")
    predicted_error: float | None = Field(description="tolerance jobs: the plan's, in its mode's units")
    measured_stderr: MeasuredStderr = Field(description="the standard error of each pixel's mean, from its samples")
    error: str | None = Field(description="why it failed")
    spec: JobSpec
    plan: dict | None = Field(None, description="tolerance jobs, once planned: the local render's summary.json figures")
    levels: int | None = Field(None, description="tolerance jobs, once planned: rate levels (maps r1 .. r<levels>)")
    verify: dict | None = Field(None, description="tolerance jobs: the verification round's verdict, once it has run")


# the 200 documented (it was an empty schema), the answer still the dict the route builds
SUMMARY = {200: {"model": Summary, "description": "figures of the render"}, **NOT_YET}


@router.get("/{job_id}/summary.json", responses=SUMMARY)
def summary(job_id: str, store: StoreDep, owner: Owner, later: BackgroundTasks):
    """Figures of the render: samples and rays per stage, time per stage, predicted and measured
    error. Available once any task is committed."""
    job = get_job(store, job_id, owner)
    f = job.fields
    sums = merged_sums(store, job, later)
    err = stderr_map(sums, f["width"], f["height"])

    def span(a, b):
        return f[b] - f[a] if a in f and b in f else None

    out = {
        "id": job.id, "state": job.state, "width": f["width"], "height": f["height"],
        "samples_per_pixel": {"min": int(sums.count.min()), "mean": float(sums.count.mean()),
                              "max": int(sums.count.max())},
        "rays": {"pilot": f.get("pilot_rays", 0), "final": f.get("final_rays", 0),
                 "final_predicted": f.get("final_predicted_rays"), "total": int(sums.rays.sum())},
        "tasks": {"pilot": f.get("pilot_total"), "final": f.get("final_total")},
        "seconds": {"queued": span("created", "started"), "pilot": span("started", "pilot_finished"),
                    "scheduling": span("pilot_finished", "scheduled"), "final": span("scheduled", "finished"),
                    "total": span("created", "finished")},
        "predicted_error": f.get("predicted_error"),
        "measured_stderr": {"mean": float(err.mean()), "max": float(err.max())},
        "error": f.get("error"),
        "spec": job.spec.model_dump(mode="json", exclude_none=True),
    }
    if job.spec.tolerance is not None:
        # renderer.job.summary's numbers: stored by the scheduling stage, the final stage's
        # measured figures added from the final tasks' merged sums (pilot samples excluded).
        stored = store.plan(job_id).get("summary")
        if stored is not None:
            plan_summary = json.loads(stored)
            if job.state == keys.DONE:
                plan_summary["final"] = {"camera_samples": int(sums.count.sum()), "rays": int(sums.rays.sum())}
            out["plan"] = plan_summary
            out["levels"] = plan_summary.get("levels")
        if f.get("verdict"):  # the verification round's (renderer.verify), once it has run
            out["verify"] = json.loads(f["verdict"])
        out["rays"]["total"] = f.get("pilot_rays", 0) + f.get("final_rays", 0)
    return out
