"""Every error the API answers is JSON with a `detail`; none is a traceback.

- 4xx from validation name the field: {"detail": [{"loc": ["body", "spp"], "msg": ..., "type": ...}]}
- `ApiError(status, message, **extra)` for the rest (404 unknown job, 409 wrong state with `state`)
- Redis unreachable: 503 {"detail": "Redis is unreachable ...", "redis": <url without password>}
- Redis refusing the API (password, ACL user): 503 {"detail": "Redis at ... refuses the API ...", "redis": ...}
- Redis full (a write refused at maxmemory, or a new job over service/capacity.py's headroom): 507
- anything unexpected: 500 {"detail": "internal error (<type>)"} and the traceback in the log only
"""
from __future__ import annotations

import json
import logging
from urllib.parse import urlsplit

import redis
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.redis_conn import REDIS_DOWN, REDIS_REFUSES

log = logging.getLogger("tolfarm.api")


class ErrorResponse(JSONResponse):
    """An error's JSON, which may name what the client sent: a lone surrogate ("\\ud800", valid JSON,
    no Unicode text) in a key it names cannot be UTF-8, and starlette's rendering of it raised a
    UnicodeEncodeError, a 500 (a bad-input sweep, session 35); such a body is ASCII, the surrogate
    written as the escape the client sent."""

    def render(self, content) -> bytes:
        try:
            return super().render(content)
        except UnicodeEncodeError:
            return json.dumps(content, ensure_ascii=True, allow_nan=False, separators=(",", ":")).encode("ascii")


class ApiError(Exception):
    def __init__(self, status: int, message: str, headers: dict[str, str] | None = None, **extra):
        self.status, self.message, self.headers, self.extra = status, message, headers, extra


class FieldError(BaseModel):
    loc: list[str | int]  # where: "body", "query", "path" then the field path
    msg: str
    type: str


class ErrorBody(BaseModel):
    """Every 4xx/5xx body: `detail` is a message, or the list of fields at fault; some errors add
    context (`state` of a job for 409, `redis` for 503, `limit` for 429)."""
    model_config = ConfigDict(extra="allow")
    detail: str | list[FieldError]


_MEANING = {400: "the body is not parseable JSON (e.g. nested too deeply), naming `body`",
            401: "missing or unknown bearer token (when TOLFARM_API_TOKENS is set)",
            404: "no such resource (or not the caller's)",
            408: "the request body stopped arriving (TOLFARM_BODY_STALL_S) before its Content-Length",
            409: "the job is not in a state that allows this; `state` says which it is in",
            413: "request body over the configured size limit",
            415: "the body was not sent as Content-Type: application/json",
            422: "invalid request, naming every field at fault",
            429: "too many unfinished jobs for this token",
            503: "Redis is unreachable (try again later) or refuses the API (its password or user)",
            507: "Redis is full, or nearly (a new job's headroom): what would store more is refused until "
                 "there is room"}


def responses(*codes: int) -> dict:
    """OpenAPI `responses` declaring these error statuses with the ErrorBody schema."""
    return {c: {"model": ErrorBody, "description": _MEANING[c]} for c in codes}


def field_error(status: int, loc: list, msg: str, kind: str = "value_error") -> ApiError:
    """A 4xx that names the offending field like pydantic's own errors."""
    return ApiError(status, "", errors=[{"loc": loc, "msg": msg, "type": kind}])


# A 422 lists at most this many errors, then one entry counting the rest: a 2.3 MB body of 200k
# unknown keys made an 18 MB answer that took the event loop 3.2 s (and /healthz with it); a client
# fixes its request from the first few errors anyway.
MAX_ERRORS = 50


def _jsonable_errors(errors) -> list[dict]:
    """pydantic error dicts carry the input and exception objects; keep what JSON can hold. At
    most MAX_ERRORS of them, then {"loc": ["body"], "type": "too_many_errors"} saying how many
    more there were (the same shape: a list of loc / msg / type)."""
    out = []
    if len(errors) > MAX_ERRORS:
        return _jsonable_errors(errors[:MAX_ERRORS]) + [_more(len(errors) - MAX_ERRORS)]
    for e in errors:
        msg = str(e.get("msg", ""))
        if isinstance(e.get("ctx"), dict) and e["ctx"].get("error") and e.get("type") == "json_invalid":
            msg = f"{msg}: {e['ctx']['error']}"  # say what is wrong with the JSON, not only where
        out.append({"loc": list(e.get("loc", ())), "msg": msg, "type": str(e.get("type", "value_error"))})
    return out


def _more(more: int) -> dict:
    return {"loc": ["body"], "msg": f"{more} more error{'s' if more > 1 else ''} not listed "
                                    f"(the first {MAX_ERRORS} are)", "type": "too_many_errors"}


def _capped(errors: list[dict]) -> list[dict]:
    """An ApiError's own list (a scene's problems: renderer.scene.SceneError) capped as
    _jsonable_errors caps pydantic's: 50 000 vertices of strings in an 0.9 MB scene were 150 000
    errors, a 16 MB answer (a bad-input sweep, session 33)."""
    return errors if len(errors) <= MAX_ERRORS else errors[:MAX_ERRORS] + [_more(len(errors) - MAX_ERRORS)]


def _not_json(req: Request, errors) -> str | None:
    """The request's content type (or 'no content type') where a body failed validation and was
    not sent as JSON: FastAPI then reads it as form data and says only that the body is not an
    object, which sends the client looking for a field at fault instead of at its header."""
    kind = req.headers.get("content-type", "").split(";")[0].strip().lower()
    if kind == "application/json" or kind.endswith("+json"):
        return None
    if not any(tuple(e.get("loc", ()))[:1] == ("body",) for e in errors):
        return None
    return repr(kind) if kind else "no content type"


def install(app: FastAPI) -> None:
    document_validation_errors(app)

    @app.exception_handler(ApiError)
    async def api_error(_req: Request, exc: ApiError):
        if "errors" in exc.extra:
            return ErrorResponse({"detail": _capped(exc.extra["errors"])}, status_code=exc.status, headers=exc.headers)
        return ErrorResponse({"detail": exc.message, **exc.extra}, status_code=exc.status,
                            headers=exc.headers)

    @app.exception_handler(RequestValidationError)
    async def validation_error(req: Request, exc: RequestValidationError):
        wrong = _not_json(req, exc.errors())
        if wrong is not None:
            return ErrorResponse({"detail": [{"loc": ["header", "content-type"], "type": "content_type", "msg": (
                f"the body must be JSON sent as Content-Type: application/json, not {wrong}")}]},
                status_code=415)
        return ErrorResponse({"detail": _jsonable_errors(exc.errors())}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(_req: Request, exc: StarletteHTTPException):
        if exc.status_code == 400 and exc.__cause__ is not None:  # FastAPI could not parse the body
            cause = exc.__cause__
            why = ("nested too deeply" if isinstance(cause, RecursionError)
                   else f"{type(cause).__name__}: {str(cause)[:200]}")
            return ErrorResponse({"detail": [{"loc": ["body"], "msg": f"the body is not parseable JSON "
                                             f"({why})", "type": "json_invalid"}]}, status_code=400)
        return ErrorResponse({"detail": exc.detail}, status_code=exc.status_code, headers=exc.headers)

    for cls in REDIS_DOWN:
        app.add_exception_handler(cls, _redis_down)
    for cls in REDIS_REFUSES:  # more specific than REDIS_DOWN's ConnectionError: these handlers win
        app.add_exception_handler(cls, _redis_refuses)
    app.add_exception_handler(redis.OutOfMemoryError, _redis_full)

    @app.exception_handler(Exception)
    async def unexpected(_req: Request, exc: Exception):
        log.exception("unexpected error")
        return ErrorResponse({"detail": f"internal error ({type(exc).__name__})"}, status_code=500)


def document_validation_errors(app: FastAPI) -> None:
    """The 422 FastAPI documents by itself (HTTPValidationError, on every route with a parameter)
    becomes ErrorBody, the shape validation_error answers: routes that declare no 422 of their own
    (GET /v1/jobs/{id}, the listing) published a body the API never sends. FastAPI has no setting
    for the default's schema, so the generated one is mended once, here, for every router."""
    generate = app.openapi
    ours = {"description": _MEANING[422],
            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}}}
    theirs = {"$ref": "#/components/schemas/HTTPValidationError"}

    def openapi() -> dict:
        if app.openapi_schema is None:
            spec = generate()
            for operations in spec.get("paths", {}).values():
                for op in operations.values():
                    default = op.get("responses", {}).get("422", {})
                    if default.get("content", {}).get("application/json", {}).get("schema") == theirs:
                        op["responses"]["422"] = ours
            schemas = spec.get("components", {}).get("schemas", {})
            if "HTTPValidationError" in schemas:
                schemas.setdefault("ErrorBody", ErrorBody.model_json_schema(
                    ref_template="#/components/schemas/{model}"))
                schemas.setdefault("FieldError", FieldError.model_json_schema())
                schemas["ErrorBody"].pop("$defs", None)
                for unused in ("HTTPValidationError", "ValidationError"):
                    schemas.pop(unused, None)
        return app.openapi_schema

    app.openapi = openapi


async def _redis_full(_request: Request, exc: Exception):
    return ErrorResponse({"detail": f"Redis is full (maxmemory reached, it refuses writes): {exc}; try "
                                   "again once finished jobs have expired or were cancelled"},
                        status_code=507, headers={"Retry-After": "30"})


async def _redis_refuses(request: Request, exc: Exception):
    """503, as for an outage (the farm cannot serve), in words that say what to fix: a password
    Redis refused was "Redis is unreachable, try again shortly (AuthenticationError: HELLO must be
    called with the client already authenticated, ...)", and an ACL user without a command the API
    runs (NoPermissionError) a 500."""
    return ErrorResponse({"detail": refusal(request.app.state.settings, exc),
                         "redis": request.app.state.settings.redacted_url()}, status_code=503)


def refusal(settings, exc: Exception) -> str:
    """What Redis refused the API (one of REDIS_REFUSES) and who mends it; redis-py's words for a
    URL without the password name its protocol (HELLO), not what is missing."""
    if isinstance(exc, redis.AuthenticationError) and urlsplit(settings.redis_url).password is None:
        why = "it requires a password and the API's Redis URL gives none"
    else:
        why = str(exc)
    return (f"Redis at {settings.redacted_url()} refuses the API: {why}; the farm's operator must correct "
            "the password or user in its Redis URL (TOLFARM_REDIS_URL) or in Redis")


async def _redis_down(request: Request, exc: Exception):
    settings = request.app.state.settings
    return ErrorResponse(
        {"detail": f"Redis is unreachable, try again shortly ({type(exc).__name__}: {exc})",
         "redis": settings.redacted_url()},
        status_code=503, headers={"Retry-After": "2"})
