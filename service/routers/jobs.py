"""Jobs: submit, inspect, list, cancel, retry."""
from __future__ import annotations

import time
from typing import Literal

from fastapi import APIRouter, BackgroundTasks, Query, Response
from pydantic import BaseModel, Field

from service import keys
from service.auth import (PROTECTED, Owner, check_in_flight, in_flight_refusal, no_job, owned_job, owned_page,
                          owns_scene)
from service.capacity import check_room
from service.deps import NO_QUERY, SettingsDep, StoreDep, query_takes
from service.errors import ApiError, field_error, responses
from service.heap import TRIM_PIXELS, release_free_memory
from service.jobs import InFlightFull, Job, RetryRaced
from service.jobspec import JobSpec
from service.routers.scenes import import_upload, store_scene, validate_scene
from service.scheduling import pilot_tasks, planner_available

router = APIRouter(prefix="/v1/jobs", tags=["jobs"], **PROTECTED)

State = Literal["queued", "pilot", "scheduling", "final", "done", "failed", "cancelled"]


class StageProgress(BaseModel):
    # the units and meanings in Field descriptions, not comments: /openapi.json and /docs carry
    # only the former, and a client read "created: number" without knowing it was unix seconds
    tasks_done: int = Field(description="tasks of the stage committed")
    tasks_total: int | None = Field(description="the stage's tasks; null until the stage is planned")
    rays_done: int = Field(description="rays traced by the stage's committed tasks")
    # pilot: its tiles share spp, rates and (but for the image's edge tiles) size, so the rays of
    # the tiles done so far extrapolate to the rest
    rays_predicted: int | None = Field(description=(
        "final: the cost model's prediction, once the pilot is done; pilot: the rays of the tiles done "
        "so far extrapolated to all of them (exact once every tile is in); null before then"))


class JobStatus(BaseModel):
    id: str
    state: State
    stage: str = Field(description=(
        "the stage the job is in, or ended in: pilot, scheduling, final, or verify (the verification "
        "round, its state staying final)"))
    scene_id: str
    width: int = Field(description="pixels")
    height: int = Field(description="pixels")
    priority: int = Field(description="0-9, higher is taken first")
    created: float = Field(description="unix seconds")
    started: float | None = Field(description="unix seconds a worker first took one of its tasks")
    finished: float | None = Field(description="unix seconds it ended (done, failed or cancelled)")
    elapsed: float = Field(description="seconds since it was created, until it ended")
    eta: float | None = Field(description=(
        "seconds left, from the final stage's measured ray rate and predicted rays; null outside the "
        "final stage"))
    predicted_error: float | None = Field(description=(
        "tolerance jobs: the plan's predicted error, in the units of its tolerance mode; null before "
        "the plan and for spp jobs"))
    progress: dict[str, StageProgress] = Field(description="by stage: pilot, final")
    error: str | None = Field(description="why it failed")
    spec: JobSpec
    urls: dict[str, str]


class JobCreated(BaseModel):
    id: str
    state: State
    urls: dict[str, str]
    warnings: list[str] = []  # what an imported scene approximates (e.g. Mitsuba's pixel filter)


class JobPage(BaseModel):
    jobs: list[JobStatus]
    total: int
    offset: int
    limit: int


def urls(job_id: str) -> dict[str, str]:
    base = f"/v1/jobs/{job_id}"
    return {"self": base, "image_png": f"{base}/image.png", "image_exr": f"{base}/image.exr",
            "summary": f"{base}/summary.json", "cancel": base, "retry": f"{base}/retry"}


def status(job: Job, now: float | None = None) -> JobStatus:
    """The public view of a job hash."""
    f = job.fields
    now = time.time() if now is None else now
    end = f.get("finished") or now
    eta = None
    predicted = f.get("final_predicted_rays")
    if job.state == keys.FINAL and predicted and f.get("final_rays") and f.get("scheduled"):
        rate = f["final_rays"] / max(now - f["scheduled"], 1e-6)
        eta = max(predicted - f["final_rays"], 0) / rate
    elif job.state == keys.FINAL and predicted and f.get("pilot_rays") and f.get("started") \
            and f.get("pilot_finished"):
        # No final task committed yet: the pilot's measured ray rate stands in.
        rate = f["pilot_rays"] / max(f["pilot_finished"] - f["started"], 1e-6)
        eta = predicted / rate
    return JobStatus(
        id=job.id, state=job.state, stage=f.get("stage", keys.PILOT), scene_id=f["scene_id"],
        width=f["width"], height=f["height"], priority=f["priority"], created=f["created"],
        started=f.get("started"), finished=f.get("finished"), elapsed=end - f["created"], eta=eta,
        predicted_error=f.get("predicted_error"),
        progress={
            "pilot": StageProgress(tasks_done=f.get("pilot_done", 0), tasks_total=f.get("pilot_total"),
                                   rays_done=f.get("pilot_rays", 0), rays_predicted=_pilot_rays(f)),
            "final": StageProgress(tasks_done=f.get("final_done", 0), tasks_total=f.get("final_total"),
                                   rays_done=f.get("final_rays", 0), rays_predicted=predicted)},
        error=f.get("error"), spec=job.spec, urls=urls(job.id))


def _pilot_rays(f: dict) -> int | None:
    """The pilot stage's predicted rays: measured per tile so far, times the tiles."""
    done, total, rays = f.get("pilot_done", 0), f.get("pilot_total"), f.get("pilot_rays", 0)
    if not done or not total:
        return None
    return int(rays) if done >= total else int(round(rays / done * total))


def get_job(store, job_id: str, owner: str) -> Job:
    """The caller's job; 404 if there is none or it is another token's (service/auth.py)."""
    return owned_job(store, job_id, owner)


@router.post("", status_code=201, response_model=JobCreated,
             responses=responses(400, 408, 413, 415, 422, 429, 507), dependencies=[NO_QUERY])
def create_job(spec: JobSpec, store: StoreDep, settings: SettingsDep, response: Response, owner: Owner,
               later: BackgroundTasks):
    check_in_flight(store, owner, settings.max_jobs_in_flight)
    warnings: list[str] = []
    if spec.scene is not None:
        imported = import_upload(spec.scene, settings, ["body", "scene"], spec.format, spec.meshes, spec.params)
        scene, warnings = imported.scene, list(imported.warnings)
        check_room(store.r, settings.redis_headroom, scene.camera.width, scene.camera.height)
        scene_id = store_scene(store, scene, owner)
    else:
        raw = store.scene_json(spec.scene_id)
        if raw is None or not owns_scene(owner, spec.scene_id, raw):
            raise field_error(422, ["body", "scene_id"], f"no scene {spec.scene_id} (upload it with "
                                                          "POST /v1/scenes)")
        scene = validate_scene(raw, settings, ["body", "scene_id"])
        check_room(store.r, settings.redis_headroom, scene.camera.width, scene.camera.height)
        scene_id = spec.scene_id
    width, height = scene.camera.width, scene.camera.height
    check_limits(spec, width, height, settings)
    spec = farm_limits(spec, settings)
    tiles = -(-width // spec.tile_size) * -(-height // spec.tile_size)  # counted before any is built
    max_tasks = min(settings.max_tasks, spec.limits.max_tasks or settings.max_tasks)
    if tiles > max_tasks:
        raise field_error(422, ["body", "tile_size"], f"{tiles} pilot tiles exceed the limit of "
                                                      f"{max_tasks}: use larger tiles")
    tasks = pilot_tasks(spec, width, height)
    if width * height >= TRIM_PIXELS:  # building and storing a 4096^2 job's 16 384 tasks left
        later.add_task(release_free_memory)  # 1.1 GB of freed heap resident until a later trim
    try:  # the limit again, atomically with the admission (two submissions may both pass above)
        job_id = store.create(spec, scene_id, width, height, tasks, owner=owner,
                              max_in_flight=settings.max_jobs_in_flight)
    except InFlightFull as full:
        raise in_flight_refusal(full) from None
    response.headers["Location"] = f"/v1/jobs/{job_id}"
    return JobCreated(id=job_id, state=keys.QUEUED, urls=urls(job_id), warnings=warnings)


def farm_limits(spec: JobSpec, settings) -> JobSpec:
    """A tolerance job's N is only known at scheduling: store the farm's caps in its limits (the
    tighter of the job's and the farm's), so the scheduling stage refuses a plan over either, and
    cuts its final stage into no more than max_tasks tasks (the worker does not read the API's
    settings)."""
    if spec.tolerance is None:
        return spec
    lim = spec.limits
    return spec.model_copy(update={"limits": lim.model_copy(update={
        "max_rays": min(settings.max_rays, lim.max_rays or settings.max_rays),
        "max_spp": min(settings.max_spp, lim.max_spp or settings.max_spp),
        "max_tasks": min(settings.max_tasks, lim.max_tasks or settings.max_tasks)})})


def check_limits(spec: JobSpec, width: int, height: int, settings) -> None:
    """Refuse, before any work is queued, what the farm or the job's own limits do not allow."""
    if spec.tolerance is not None and not planner_available():
        raise field_error(422, ["body", "tolerance"], "rendering to a tolerance is not available in "
                                                      "this build yet: give spp instead")
    spp = spec.spp if spec.spp is not None else spec.pilot_spp
    if spp > settings.max_spp:
        raise field_error(422, ["body", "spp" if spec.spp else "pilot", ], f"{spp} samples per pixel "
                          f"exceed the farm's limit of {settings.max_spp}")
    least_rays = width * height * spp  # one camera ray per sample at the very least
    limit = min(settings.max_rays, spec.limits.max_rays or settings.max_rays)
    if least_rays > limit:
        raise field_error(422, ["body", "limits", "max_rays"] if spec.limits.max_rays else ["body", "spp"],
                          f"the job needs at least {least_rays} rays ({width} x {height} pixels x "
                          f"{spp} samples), over the ray limit of {limit}")


@router.get("", response_model=JobPage, dependencies=[query_takes("state", "offset", "limit")])
def list_jobs(store: StoreDep, owner: Owner, state: State | None = None,
              offset: int = Query(0, ge=0, le=10**9), limit: int = Query(50, ge=1, le=500)):
    jobs, total = owned_page(store, owner, state, offset, limit)
    return JobPage(jobs=[status(j) for j in jobs], total=total, offset=offset, limit=limit)


@router.get("/{job_id}", response_model=JobStatus, responses=responses(404))
def read_job(job_id: str, store: StoreDep, owner: Owner):
    return status(get_job(store, job_id, owner))


@router.delete("/{job_id}", response_model=JobStatus, responses=responses(404, 409, 422), dependencies=[NO_QUERY])
def cancel_job(job_id: str, store: StoreDep, owner: Owner):
    return _transition(store, job_id, owner, store.cancel, "nothing to cancel")


@router.post("/{job_id}/retry", response_model=JobStatus, responses=responses(404, 409, 422, 429, 507),
             dependencies=[NO_QUERY])
def retry_job(job_id: str, store: StoreDep, settings: SettingsDep, owner: Owner):
    """A retried job is in flight again: refused (429, as POST /v1/jobs) at the owner's limit, and
    (507) where its memory reservation would take Redis into its headroom, as a new job's would
    (admitted past it, the jobs admitted could no longer all finish: a QA sweep, session 27)."""
    def room(job: Job) -> None:  # the failed job as the retry read it
        check_room(store.r, settings.redis_headroom, job.get("width"), job.get("height"))

    def retry(jid: str):
        try:
            return store.retry(jid, settings.max_jobs_in_flight, admit=room)
        except InFlightFull as full:
            raise in_flight_refusal(full) from None
        except RetryRaced:
            raise ApiError(409, f"job {jid} failed again while it was being retried: nothing changed, "
                                "retry it again", state=keys.FAILED) from None

    return _transition(store, job_id, owner, retry, "only a failed job can be retried")


def _transition(store, job_id: str, owner: str, change, refusal: str) -> JobStatus:
    """Apply a state change (store.cancel / store.retry); 404 if the job is gone, 409 if refused."""
    get_job(store, job_id, owner)
    ok, old = change(job_id)
    if not ok:
        if old is None:
            raise no_job(job_id, store.queue.retention)
        raise ApiError(409, f"job {job_id} is {old}: {refusal}", state=old)
    return status(get_job(store, job_id, owner))
