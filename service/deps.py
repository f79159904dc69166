"""FastAPI dependencies: the settings, the Redis client and the job store, as `Annotated` types.

All `async`: they do no I/O, and a sync dependency costs a thread-pool hop per request (status
calls: ~31 -> ~14 thread switches, 1.9 -> 1.6 ms of API CPU each, measured by bench/load.py runs)."""
from __future__ import annotations

from typing import Annotated

import redis
from fastapi import Depends, Request

from service.errors import field_error
from service.jobs import JobStore
from service.settings import Settings


async def get_app_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_redis(request: Request) -> redis.Redis:
    return request.app.state.redis


SettingsDep = Annotated[Settings, Depends(get_app_settings)]
RedisDep = Annotated[redis.Redis, Depends(get_redis)]


async def get_store(r: RedisDep, settings: SettingsDep) -> JobStore:
    return JobStore(r, retention=settings.retention)


StoreDep = Annotated[JobStore, Depends(get_store)]


def query_takes(*names: str):
    """A dependency: 422 for a query parameter the route does not read, or one given twice.
    Unchecked, a filter the listing does not apply answered as if it had (`?state=done&state=final`
    listed the final jobs alone, the last value winning; `?State=done` or `?status=done` every
    job), and a POST or DELETE took `?x=1` without a word where the listing refused it."""
    takes = f"takes {', '.join(names)}" if names else "takes no query parameters"

    async def check(request: Request) -> None:
        seen = set()
        for name, _ in request.query_params.multi_items():
            if name not in names:
                raise field_error(422, ["query", name], f"unknown query parameter {name!r}: "
                                  f"{request.method} {request.url.path} {takes}", "extra_forbidden")
            if name in seen:
                raise field_error(422, ["query", name], f"{name} is given more than once: "
                                  f"{request.method} {request.url.path} takes one value")
            seen.add(name)

    return Depends(check)


NO_QUERY = query_takes()  # the routes that read no query parameter
