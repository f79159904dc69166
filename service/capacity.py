"""Room in Redis for a new job: refuse it (507) while Redis is near its memory limit.

Redis runs the farm with `maxmemory` and `maxmemory-policy noeviction` (evicting a job's keys would
silently lose work). Once it is full, every write fails with an OOM error, and a job that is already
running could no longer commit its results. So every unfinished job holds a reservation of its
estimated size (service.keys.MEM_RESERVED), and a new job is refused while
`used_memory + reserved + its estimated size > (1 - headroom) * maxmemory`; the client is told why
(507 Insufficient Storage, with the figures) instead of the job failing later. The memory in use
already holds part of the running jobs' reservations, so the check errs on the side of refusing:
the jobs it admits can all finish.

A Redis without `maxmemory` (0) has no limit to check: every job is accepted.
"""
from __future__ import annotations

from dataclasses import dataclass

import redis

from service import keys
from service.errors import ApiError

# Bytes of Redis memory one pixel of a job takes over its life (task specs, pilot and final results,
# plan, image cache). Measured with MEMORY USAGE on finished jobs: ~250 B/pixel for a uniform job,
# ~430 B/pixel for a tolerance job with 3 rate levels, plus ~80 B/pixel of image cache; doubled so an
# estimate is never the reason Redis fills up. At 4096^2 a job took ~350 B/pixel (used_memory,
# bench/farm_memory.py).
JOB_BYTES_PER_PIXEL = 1024
# ... plus this much a job whatever its size: a 48^2 tolerance job (2304 pixels, 2.4 MB at the
# per-pixel figure) raised used_memory by 3.7 MiB (a fault sweep, session 26): its streams' entries,
# task specs and hashes, and the allocator's rounding weigh most in a small job
JOB_FIXED_BYTES = 4 << 20


@dataclass(frozen=True)
class Memory:
    """Redis's memory figures, bytes. `limit` 0 means no maxmemory."""

    used: int
    limit: int


def redis_memory(r: redis.Redis) -> Memory:
    info = r.info("memory")
    return Memory(int(info["used_memory"]), int(info.get("maxmemory", 0)))


def job_bytes(width: int, height: int) -> int:
    """Estimated Redis memory of a job of width x height pixels, bytes (an upper bound)."""
    return JOB_FIXED_BYTES + width * height * JOB_BYTES_PER_PIXEL


def reserved_bytes(r: redis.Redis) -> int:
    """Bytes reserved for the unfinished jobs (service.keys.MEM_RESERVED)."""
    return max(int(r.get(keys.MEM_RESERVED) or 0), 0)


def check_room(r: redis.Redis, headroom: float, width: int, height: int) -> None:
    """Raise ApiError 507 if a width x height job would take Redis into its headroom.

    headroom: fraction of maxmemory kept free for the jobs already running (Settings.redis_headroom).
    """
    mem = redis_memory(r)
    if mem.limit <= 0:
        return
    need = job_bytes(width, height)
    reserved = reserved_bytes(r)
    allowed = int((1.0 - headroom) * mem.limit)
    if mem.used + reserved + need > allowed:
        raise ApiError(
            507, f"Redis is nearly full: {_mib(mem.used)} used of its maxmemory {_mib(mem.limit)} and "
                 f"{_mib(reserved)} reserved for the unfinished jobs; this job needs about {_mib(need)} "
                 f"and {headroom:.0%} is kept free; new jobs are refused until jobs finish, finished "
                 "jobs expire, jobs are cancelled or maxmemory is raised",
            used_memory=mem.used, reserved=reserved, maxmemory=mem.limit, job_bytes=need)


def _mib(n: int) -> str:
    return f"{n / 2**20:.1f} MiB"
