"""GET /v1/workers: every worker's last heartbeat."""
from __future__ import annotations

from fastapi import APIRouter
from pydantic import BaseModel, ValidationError

from service.auth import PROTECTED
from service.deps import StoreDep

router = APIRouter(prefix="/v1/workers", tags=["workers"], **PROTECTED)


class WorkerStatus(BaseModel):
    name: str  # consumer name host:pid:suffix
    host: str
    pid: int
    state: str  # starting, idle, busy, redis-down, redis-full (at its maxmemory), stopped, lost (no heartbeat for a while)
    job: str | None
    task: str | None
    last_heartbeat: float  # unix seconds
    heartbeat_age: float  # seconds
    started: float
    tiles_done: int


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
