"""GET /v1/workers: every worker's last heartbeat."""
from __future__ import annotations

from fastapi import APIRouter
from pydantic import BaseModel, Field, ValidationError

from service.auth import PROTECTED
from service.deps import StoreDep

router = APIRouter(prefix="/v1/workers", tags=["workers"], **PROTECTED)


class WorkerStatus(BaseModel):
    # descriptions, not comments: the schema carries only the former (units, the states)
    name: str = Field(description="consumer name, host:pid:suffix")
    host: str
    pid: int = Field(description="its process id on its host")
    state: str = Field(description=(
        "starting (loading its kernels), idle, busy, redis-down, redis-full (Redis at its maxmemory), "
        "stopped, crashed (its pool saw it die), lost (no heartbeat for a while)"))
    job: str | None = Field(description="the job of the task it is rendering")
    task: str | None = Field(description="the task id it is rendering")
    last_heartbeat: float = Field(description="unix seconds")
    heartbeat_age: float = Field(description="seconds since its last heartbeat")
    started: float = Field(description="unix seconds the worker started")
    tiles_done: int = Field(description="tasks it has run since it started")


class WorkerList(BaseModel):
    workers: list[WorkerStatus]


@router.get("", response_model=WorkerList)
def list_workers(store: StoreDep):
    out = []
    for w in store.workers():
        try:
            out.append(WorkerStatus.model_validate(w))
        except ValidationError:  # a heartbeat from another version of the worker: not shown
            continue
    return WorkerList(workers=out)
