"""GET /healthz (the process is up) and GET /readyz (it can reach Redis)."""
from __future__ import annotations

from fastapi import APIRouter, Depends
from fastapi.responses import JSONResponse

from service.auth import require_token
from service.deps import RedisDep, SettingsDep
from service.errors import responses
from service.redis_conn import REDIS_DOWN

router = APIRouter(tags=["health"])


@router.get("/healthz")
def healthz():
    return {"status": "ok"}


@router.get("/readyz", dependencies=[Depends(require_token)], responses=responses(401, 503))
def readyz(r: RedisDep, settings: SettingsDep):
    try:
        r.ping()
    except REDIS_DOWN as exc:
        return JSONResponse({"status": "unavailable", "detail": f"Redis is unreachable: {exc}",
                             "redis": settings.redacted_url()}, status_code=503)
    return {"status": "ready", "redis": settings.redacted_url()}
