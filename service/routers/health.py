"""GET /healthz (the process is up) and GET /readyz (it can reach Redis)."""
from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Depends
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field

from service.auth import require_token
from service.deps import RedisDep, SettingsDep
from service.errors import refusal, responses
from service.redis_conn import REDIS_DOWN, REDIS_REFUSES

router = APIRouter(tags=["health"])


class Health(BaseModel):
    status: Literal["ok"]


class Ready(BaseModel):
    status: Literal["ready"]
    redis: str = Field(description="the Redis URL the API uses, its password as ***")


class Unready(BaseModel):
    status: Literal["unavailable"]
    detail: str = Field(description="why Redis cannot serve the API: unreachable, or refusing it")
    redis: str = Field(description="the Redis URL the API uses, its password as ***")


# documented through responses= (their 200s were empty schemas), the answers still the dicts and
# the JSONResponse the routes build: a response_model would not cover readyz's own 503
@router.get("/healthz", responses={200: {"model": Health, "description": "the process is up"}})
def healthz():
    return {"status": "ok"}


@router.get("/readyz", dependencies=[Depends(require_token)], responses={
    **responses(401), 200: {"model": Ready, "description": "Redis answers"},
    503: {"model": Unready, "description": "Redis is unreachable or refuses the API"}})
def readyz(r: RedisDep, settings: SettingsDep):
    try:
        r.ping()
    except REDIS_REFUSES as exc:  # before REDIS_DOWN, which holds the first two
        return JSONResponse({"status": "unavailable", "detail": refusal(settings, exc),
                             "redis": settings.redacted_url()}, status_code=503)
    except REDIS_DOWN as exc:
        return JSONResponse({"status": "unavailable", "detail": f"Redis is unreachable: {exc}",
                             "redis": settings.redacted_url()}, status_code=503)
    return {"status": "ready", "redis": settings.redacted_url()}
