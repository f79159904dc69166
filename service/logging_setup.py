"""Structured logs: one JSON object per line on stderr, from the API and from every worker.

Each line has `ts` (UTC, ISO 8601), `level`, `logger`, `pid`, `msg`, then the fields of the
surrounding `log_context(...)` (a worker sets `worker`, and `job`, `task`, `kind` while it runs a
task; the API sets `job` for requests about one job) and any `extra={...}` of the call; a traceback
goes in `exc`. A log shipper can then select every line of one job or task across hosts:

    {"ts": "2026-12-12T07:30:01.123Z", "level": "info", "logger": "tolfarm.worker", "pid": 4242,
     "msg": "task committed", "worker": "host:4242:a1b2c3", "job": "9f...", "task": "p3",
     "kind": "pilot", "outcome": "committed", "seconds": 0.41}
"""
from __future__ import annotations

import contextvars
import json
import logging
import re
import sys
import time
from contextlib import contextmanager

_context: contextvars.ContextVar[dict] = contextvars.ContextVar("tolfarm_log_context", default={})

# Attributes every LogRecord has: anything else on a record came from `extra=` and is logged.
_STANDARD = set(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {"message", "asctime", "taskName"}


@contextmanager
def log_context(**fields):
    """Add fields to every log line written in this block (this thread / task only)."""
    token = _context.set({**_context.get(), **fields})
    try:
        yield
    finally:
        _context.reset(token)


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        out = {"ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
               + f".{int(record.msecs):03d}Z",
               "level": record.levelname.lower(), "logger": record.name, "pid": record.process,
               "msg": record.getMessage()}
        out.update(_context.get())
        out.update({k: v for k, v in vars(record).items() if k not in _STANDARD and not k.startswith("_")})
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


def configure(level: int = logging.INFO, stream=None) -> None:
    """Send every logger's records (ours, uvicorn's, redis-py's) to one JSON handler on stderr.
    Idempotent: a second call replaces the handler instead of adding one."""
    root = logging.getLogger()
    for h in list(root.handlers):
        if getattr(h, "_tolfarm", False):
            root.removeHandler(h)
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.setFormatter(JsonFormatter())
    handler._tolfarm = True
    root.addHandler(handler)
    root.setLevel(level)
    # Python warnings (numpy's RuntimeWarnings from the renderer's divisions, deprecations) go
    # through the logger "py.warnings" into the same JSON lines, instead of raw text on stderr
    logging.captureWarnings(True)


_JOB_PATH = r"^/v1/jobs/([0-9a-f]{1,64})(?:/|$)"  # the job a request is about, if any
access = logging.getLogger("tolfarm.api.access")


class RequestLog:
    """ASGI middleware: one line per request (method, path, status, ms; `job` when the path names
    one). Reads (GET/HEAD answered below 400) at DEBUG, since dashboards poll; the rest at INFO."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        t0, status = time.perf_counter(), [500]

        async def sending(message):
            if message["type"] == "http.response.start":
                status[0] = message["status"]
            await send(message)

        m = re.match(_JOB_PATH, scope["path"])
        with log_context(**({"job": m.group(1)} if m else {})):
            try:
                await self.app(scope, receive, sending)
            finally:
                quiet = scope["method"] in ("GET", "HEAD") and status[0] < 400
                access.log(logging.DEBUG if quiet else logging.INFO, "%s %s %d", scope["method"],
                           scope["path"], status[0], extra={
                               "method": scope["method"], "path": scope["path"], "status": status[0],
                               "ms": round(1000 * (time.perf_counter() - t0), 2)})
