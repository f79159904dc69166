"""GET /healthz (the process is up) and GET /readyz (it can reach Redis)."""
from __future__ import annotations

from fastapi import APIRouter, Depends
from fastapi.responses import JSONResponse

from service.auth import require_token
from service.deps import RedisDep, SettingsDep
from service.errors import refusal, responses
from service.redis_conn import REDIS_DOWN, REDIS_REFUSES

router = APIRouter(tags=["health"])


@router.get("/healthz")
def healthz():
    return {"status": "ok"}


@router.get("/readyz", dependencies=[Depends(require_token)], responses=responses(401, 503))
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
