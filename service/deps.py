"""FastAPI dependencies: the settings, the Redis client and the job store, as `Annotated` types."""
from __future__ import annotations

from typing import Annotated

import redis
from fastapi import Depends, Request

from service.jobs import JobStore
from service.settings import Settings


def get_app_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_redis(request: Request) -> redis.Redis:
    return request.app.state.redis


SettingsDep = Annotated[Settings, Depends(get_app_settings)]
RedisDep = Annotated[redis.Redis, Depends(get_redis)]


def get_store(r: RedisDep, settings: SettingsDep) -> JobStore:
    return JobStore(r, retention=settings.retention)


StoreDep = Annotated[JobStore, Depends(get_store)]
