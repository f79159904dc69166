"""Redis clients of the API and the workers: URL with password / TLS, timeouts, retry with backoff.

redis-py retries a command that failed on a connection error with exponential backoff (jittered,
BACKOFF_BASE .. BACKOFF_CAP seconds); after `retries` attempts the error reaches the caller (the API
turns it into a 503, the worker loop waits and tries again). A Lua script that ran but whose reply
was lost is simply run again: every script of the farm is idempotent or guarded, and the guarded
state changes a user asks for (cancel, retry) carry the request's token, so that their second run
answers as the first did instead of refusing (worker/lua.py TRANSITION, RETRY).
"""
from __future__ import annotations

import redis
import redis.exceptions as rx
from redis.backoff import ExponentialWithJitterBackoff
from redis.retry import Retry

from service import keys

# What counts as "Redis is unreachable" everywhere (API 503, worker backoff).
REDIS_DOWN = (redis.ConnectionError, redis.TimeoutError, redis.BusyLoadingError)
# Redis answering and refusing the client: a password it does not take (or none where it needs one),
# an ACL user not allowed a command. Not an outage (the first two are ConnectionErrors all the same):
# waiting does not mend it, the farm's operator does.
REDIS_REFUSES = (redis.AuthenticationError, rx.AuthorizationError, rx.NoPermissionError)


def connect(url: str, *, retries: int = keys.RETRIES, timeout: float = 5.0) -> redis.Redis:
    """A client for REDIS_URL (redis://, rediss:// for TLS, unix://), bytes replies."""
    retry = Retry(ExponentialWithJitterBackoff(cap=keys.BACKOFF_CAP, base=keys.BACKOFF_BASE), retries,
                  supported_errors=REDIS_DOWN)
    return redis.Redis.from_url(url, retry=retry, socket_timeout=timeout,
                                socket_connect_timeout=timeout, health_check_interval=30)
