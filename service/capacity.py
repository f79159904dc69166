"""Room in Redis for a new job: refuse it (507) while Redis is near its memory limit.

Redis runs the farm with `maxmemory` and `maxmemory-policy noeviction` (evicting a job's keys would
silently lose work). Once it is full, every write fails with an OOM error, and a job that is already
running could no longer commit its results. So the API keeps a headroom free for the running jobs:
a new job is refused while `used_memory + its estimated size > (1 - headroom) * maxmemory`, and the
client is told why (507 Insufficient Storage, with the figures) instead of the job failing later.

A Redis without `maxmemory` (0) has no limit to check: every job is accepted.
"""
from __future__ import annotations

from dataclasses import dataclass

import redis

from service.errors import ApiError

# Bytes of Redis memory one pixel of a job takes over its life (task specs, pilot and final results,
# plan, image cache). Measured with MEMORY USAGE on finished jobs: ~250 B/pixel for a uniform job,
# ~430 B/pixel for a tolerance job with 3 rate levels, plus ~80 B/pixel of image cache; doubled so an
# estimate is never the reason Redis fills up.
JOB_BYTES_PER_PIXEL = 1024


@dataclass(frozen=True)
class Memory:
    """Redis's memory figures, bytes. `limit` 0 means no maxmemory."""

    used: int
    limit: int


def redis_memory(r: redis.Redis) -> Memory:
    info = r.info("memory")
    return Memory(int(info["used_memory"]), int(info.get("maxmemory", 0)))


def job_bytes(width: int, height: int) -> int:
    """Estimated Redis memory of a job of width x height pixels, bytes."""
    return width * height * JOB_BYTES_PER_PIXEL


def check_room(r: redis.Redis, headroom: float, width: int, height: int) -> None:
    """Raise ApiError 507 if a width x height job would take Redis into its headroom.

    headroom: fraction of maxmemory kept free for the jobs already running (Settings.redis_headroom).
    """
    mem = redis_memory(r)
    if mem.limit <= 0:
        return
    need = job_bytes(width, height)
    allowed = int((1.0 - headroom) * mem.limit)
    if mem.used + need > allowed:
        raise ApiError(
            507, f"Redis is nearly full: {_mib(mem.used)} used of its maxmemory {_mib(mem.limit)}, "
                 f"this job needs about {_mib(need)} and {headroom:.0%} is kept free for running jobs; "
                 "new jobs are refused until finished jobs expire, jobs are cancelled or maxmemory "
                 "is raised", used_memory=mem.used, maxmemory=mem.limit, job_bytes=need)


def _mib(n: int) -> str:
    return f"{n / 2**20:.1f} MiB"
