"""The tolfarm REST API: FastAPI app factory. OpenAPI at /docs and /openapi.json.

`create_app(settings)` wires one Redis client (shared by all requests; redis-py's pool is
thread-safe and FastAPI runs the sync endpoints in a thread pool) and the routers. All state is in
Redis, so any number of API processes can serve the same farm and each can be restarted at will.
"""
from __future__ import annotations

import asyncio
import logging
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.responses import JSONResponse
import redis
from starlette.exceptions import HTTPException as StarletteHTTPException

from service import errors
from service.jobs import JobStore
from service.logging_setup import RequestLog
from service.redis_conn import REDIS_DOWN, REDIS_REFUSES, connect
from service.routers import dashboard, health, jobs, metrics, outputs, scenes, workers
from service.settings import Settings, get_settings
from worker.queue import Queue

log = logging.getLogger("tolfarm.api")


class BodyLimit:
    """ASGI middleware: refuse request bodies over `limit` bytes with 413, before they are read
    into memory (by Content-Length, and by counting when the body is streamed), and bodies that
    stop arriving for `stall_s` seconds with 408: a request whose Content-Length promised more
    than it sent held its connection and its handler until the client gave up (uvicorn has no
    body-read timeout; a bad-input sweep, session 34)."""

    def __init__(self, app, limit: int, stall_s: float):
        self.app, self.limit, self.stall_s = app, limit, stall_s

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        length = dict(scope.get("headers") or {}).get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.limit:
            return await self._refuse(scope, receive, send, 413, self._over())
        seen = 0

        async def counted():
            nonlocal seen
            try:
                msg = await asyncio.wait_for(receive(), self.stall_s)
            except asyncio.TimeoutError:
                raise _Refused(408, f"the request body stopped arriving: {seen} bytes, then nothing for "
                                    f"{self.stall_s:g} s") from None
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.limit:
                    raise _Refused(413, self._over())
            return msg

        try:
            await self.app(scope, counted, send)
        except _Refused as exc:
            await self._refuse(scope, receive, send, exc.status_code, exc.detail)

    def _over(self) -> str:
        return f"request body over the limit of {self.limit} bytes"

    @staticmethod
    async def _refuse(scope, receive, send, status: int, detail: str):
        await JSONResponse({"detail": detail}, status_code=status)(scope, receive, send)


class _Refused(StarletteHTTPException):
    """An HTTPException, so that FastAPI's body parsing passes it on as its own status (413, 408;
    it turns any other error raised while reading the body into a 400)."""


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        app.state.redis = connect(settings.redis_url, retries=2, timeout=2.0)
        try:
            Queue(app.state.redis, "api").ensure_groups()
            JobStore(app.state.redis).index_finished()  # jobs finished before keys.JOBS_EXPIRY was
        except REDIS_REFUSES as exc:  # an ACL user without XGROUP stopped the start with a traceback
            log.warning("Redis refuses the API at start (%s): answering 503 until that is corrected", exc)
        except REDIS_DOWN as exc:  # serve anyway: /readyz and every endpoint say 503 until it is back
            log.warning("Redis unreachable at start (%s): answering 503 until it is", exc)
        except redis.OutOfMemoryError as exc:  # a full Redis without the groups yet: writes say 507
            log.warning("Redis is at its maxmemory at start (%s): the consumer groups are not made", exc)
        yield
        app.state.redis.close()

    app = FastAPI(title="tolfarm", version="0.1.0", lifespan=lifespan,
                  description="Render a scene to a requested Monte Carlo error on a farm of workers.")
    app.state.settings = settings
    errors.install(app)
    for module in (scenes, jobs, outputs, workers, health, metrics):
        app.include_router(module.router)
    app.include_router(dashboard.router)  # static pages only: their data comes from the API above
    app.add_middleware(BodyLimit, limit=settings.max_body_bytes, stall_s=settings.body_stall_s)
    app.add_middleware(RequestLog)  # outermost: logs the 413s too, with the job id of the path
    return app
