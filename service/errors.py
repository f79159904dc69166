"""Every error the API answers is JSON with a `detail`; none is a traceback.

- 4xx from validation name the field: {"detail": [{"loc": ["body", "spp"], "msg": ..., "type": ...}]}
- `ApiError(status, message, **extra)` for the rest (404 unknown job, 409 wrong state with `state`)
- Redis unreachable: 503 {"detail": "Redis is unreachable ...", "redis": <url without password>}
- anything unexpected: 500 {"detail": "internal error (<type>)"} and the traceback in the log only
"""
from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.redis_conn import REDIS_DOWN

log = logging.getLogger("tolfarm.api")


class ApiError(Exception):
    def __init__(self, status: int, message: str, **extra):
        self.status, self.message, self.extra = status, message, extra


def field_error(status: int, loc: list, msg: str, kind: str = "value_error") -> ApiError:
    """A 4xx that names the offending field like pydantic's own errors."""
    return ApiError(status, "", errors=[{"loc": loc, "msg": msg, "type": kind}])


def _jsonable_errors(errors) -> list[dict]:
    """pydantic error dicts carry the input and exception objects; keep what JSON can hold."""
    out = []
    for e in errors:
        out.append({"loc": list(e.get("loc", ())), "msg": str(e.get("msg", "")),
                    "type": str(e.get("type", "value_error"))})
    return out


def install(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def api_error(_req: Request, exc: ApiError):
        if "errors" in exc.extra:
            return JSONResponse({"detail": exc.extra["errors"]}, status_code=exc.status)
        return JSONResponse({"detail": exc.message, **exc.extra}, status_code=exc.status)

    @app.exception_handler(RequestValidationError)
    async def validation_error(_req: Request, exc: RequestValidationError):
        return JSONResponse({"detail": _jsonable_errors(exc.errors())}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(_req: Request, exc: StarletteHTTPException):
        return JSONResponse({"detail": exc.detail}, status_code=exc.status_code, headers=exc.headers)

    for cls in REDIS_DOWN:
        app.add_exception_handler(cls, _redis_down)

    @app.exception_handler(Exception)
    async def unexpected(_req: Request, exc: Exception):
        log.exception("unexpected error")
        return JSONResponse({"detail": f"internal error ({type(exc).__name__})"}, status_code=500)


async def _redis_down(request: Request, exc: Exception):
    settings = request.app.state.settings
    return JSONResponse(
        {"detail": f"Redis is unreachable, try again shortly ({type(exc).__name__}: {exc})",
         "redis": settings.redacted_url()},
        status_code=503, headers={"Retry-After": "2"})
