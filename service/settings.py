"""The farm's configuration: one validated Settings object, the only place the environment is read.

Every variable is prefixed TOLFARM_ except REDIS_URL (the conventional name, also read as
TOLFARM_REDIS_URL). Command-line flags override the environment by passing keyword arguments:
`Settings(redis_url=args.redis)`.

REDIS_URL forms: redis://[:password@]host:port/db, redis://user:password@host:port/db, and
rediss://... for TLS (certificate checks per redis-py's `ssl_cert_reqs`, `ssl_ca_certs` query
parameters, e.g. rediss://:pw@host:6380/0?ssl_ca_certs=/etc/ssl/ca.pem).
"""
from __future__ import annotations

import difflib
import hashlib
import os
import re
from collections.abc import Mapping
from decimal import Decimal
from functools import lru_cache
from urllib.parse import urlsplit

from pydantic import AliasChoices, Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from service import keys


# every variable's prefix, the farm's and the client's (service.client.settings): unknown_variables
# reads the environment by it
PREFIX = "TOLFARM_"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix=PREFIX, extra="ignore", frozen=True,
                                      populate_by_name=True)

    redis_url: str = Field(
        "redis://127.0.0.1:6379/0",
        validation_alias=AliasChoices("TOLFARM_REDIS_URL", "REDIS_URL"),
        description="redis:// or rediss:// URL, with the password if Redis requires one",
    )
    host: str = Field("127.0.0.1", description="address the API binds to")
    port: int = Field(8000, ge=0, le=65535)

    # Limits per job, checked before any work is queued.
    max_width: int = Field(4096, ge=1, description="pixels")
    max_height: int = Field(4096, ge=1, description="pixels")
    max_pixels: int = Field(16_777_216, ge=1, description="width * height")
    max_triangles: int = Field(2_000_000, ge=1)
    max_spp: int = Field(1 << 20, ge=1, description="camera samples per pixel, cap of any job")
    max_rays: int = Field(10**13, ge=1, description="predicted rays per job, cap of any job")
    max_tasks: int = Field(200_000, ge=1, description="tasks per stage of one job")
    max_body_bytes: int = Field(64 * 1024 * 1024, ge=1024, description="request body limit (413)")
    body_stall_s: float = Field(30.0, gt=0, le=3600, description="seconds a request body may stop arriving (408)")
    max_json_depth: int = Field(64, ge=4, description="nesting limit of request JSON (422)")

    # Access: with tokens set every endpoint but /healthz needs `Authorization: Bearer <token>` and
    # each job and scene belongs to the token that made it (service/auth.py).
    api_tokens: str = Field("", description="comma-separated API tokens, each `token` or `name:token` "
                            "(the name owns the jobs, so a token can be rotated under its name)")
    max_jobs_in_flight: int = Field(100, ge=1, description="unfinished jobs per token (429 beyond)")

    # Queue timing (defaults from service.keys; overridable for tests and slow hosts).
    lease_ms: int = Field(keys.LEASE_MS, ge=10)
    retention: int = Field(keys.RETENTION, ge=1, description="seconds a finished job is kept")
    # Redis memory: new jobs are refused (507) while used_memory + the job's estimated size is over
    # (1 - headroom) * maxmemory, so the jobs already running can still commit (service/capacity.py).
    redis_headroom: float = Field(0.2, ge=0.0, lt=1.0, description="fraction of Redis maxmemory kept "
                                  "free for running jobs")

    # FAULT INJECTION, for the fault tests only (tests/reliability/test_poison_crash.py); never set
    # it on a farm. A worker process kills itself with SIGKILL when it starts any task of a job with
    # this seed: a task that crashes its process on every delivery (worker/faults.py).
    fault_crash_seed: int | None = Field(None, description="TEST-ONLY fault injection: workers crash "
                                         "on tasks of jobs with this seed")

    @field_validator("port", "max_width", "max_height", "max_pixels", "max_triangles", "max_spp", "max_rays",
                     "max_tasks", "max_body_bytes", "max_json_depth", "max_jobs_in_flight", "lease_ms",
                     "retention", mode="before")
    @classmethod
    def _whole_number(cls, v):
        # a count written as a float literal is that count: README gives the rays cap as 1e13,
        # and TOLFARM_MAX_RAYS=1e13 was refused as "not a valid integer" (a bad-input sweep)
        if isinstance(v, str) and re.fullmatch(r"\s*\d+(\.\d*)?[eE]\+?\d{1,2}\s*", v):
            d = Decimal(v.strip())
            if d == d.to_integral_value():
                return int(d)
        return v

    @field_validator("redis_url")
    @classmethod
    def _check_url(cls, v: str) -> str:
        parts = urlsplit(v)
        if parts.scheme not in ("redis", "rediss", "unix"):
            raise ValueError("must start with redis://, rediss:// or unix://")
        if parts.scheme != "unix" and not parts.hostname:
            raise ValueError("has no host")
        return v

    @field_validator("api_tokens")
    @classmethod
    def _check_tokens(cls, v: str) -> str:
        entries = _token_entries(v)
        # set but naming no token ("," or spaces) meant no auth at all, quietly: a typo's
        # cost should be a refusal to start, not an open API (a bad-input sweep, session 33)
        if v and not entries:
            raise ValueError("is set but names no token: leave it unset (or empty) for no auth")
        seen: dict[str, str] = {}
        for name, token in entries:
            if len(token) < 16:
                raise ValueError("every API token needs at least 16 characters")
            # what a Bearer header carries and the client sends (service.client.settings): a
            # token with a space or a control character could never be presented, so its owner
            # was locked out with 401s
            if not re.fullmatch(r"[!-~]+", token):
                raise ValueError(f"the token of {name or 'an unnamed entry'} is not printable ASCII "
                                 "without spaces, which a Bearer header could not carry")
            if seen.get(token, name) != name:  # one of its two owners lost its jobs to the other, quietly
                raise ValueError(f"one token is listed twice ({seen[token] or 'unnamed'}, {name or 'unnamed'})")
            seen[token] = name
        return v

    def tokens(self) -> dict[str, str]:
        """API token -> owner name (the `name:` given, else a digest of the token); {} = no auth."""
        return {token: name or "t" + hashlib.sha256(token.encode()).hexdigest()[:15]
                for name, token in _token_entries(self.api_tokens)}

    def redacted_url(self) -> str:
        """REDIS_URL with the password replaced, for logs and error messages."""
        return redacted(self.redis_url)


def redacted(url: str) -> str:
    """url with its password, if it holds one, replaced by ***: what logs and messages show of
    the Redis URL and of the client's server URL."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    netloc = parts.netloc.replace(f":{parts.password}@", ":***@")
    return parts._replace(netloc=netloc).geturl()


def _token_entries(value: str) -> list[tuple[str, str]]:
    """TOLFARM_API_TOKENS as (name, token) pairs, name "" where none is given. Spaces around the
    commas and the colon are not part of either: "alice: <token>" gave alice a token with a leading
    space that no request could present, and "alice :<token>" an owner "alice " besides "alice"."""
    out = []
    for entry in filter(None, (e.strip() for e in value.split(","))):
        name, _, token = entry.rpartition(":")
        out.append((name.strip(), token.strip()))
    return out


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process's settings from the environment (FastAPI dependency; tests override it)."""
    return Settings()



def variable(field: str, environ: Mapping[str, str] | None = None) -> str:
    """The environment variable Settings reads `field` from: TOLFARM_<FIELD>, and for redis_url
    the one of its pair that is set (TOLFARM_REDIS_URL first, as pydantic reads them)."""
    environ = os.environ if environ is None else environ
    if field in ("redis_url", "TOLFARM_REDIS_URL"):  # a validation error's loc is the alias
        return "TOLFARM_REDIS_URL" if "TOLFARM_REDIS_URL" in environ or "REDIS_URL" not in environ else "REDIS_URL"
    return PREFIX + field.upper()


def unknown_variables(environ: Mapping[str, str] | None = None) -> list[str]:
    """The TOLFARM_ variables set that neither the farm (Settings) nor the client
    (service.client.settings) reads, each with the name it is nearest to if any: a misspelt
    limit (TOLFARM_MAX_PIXEL=...) was ignored without a word, and the farm ran on the default."""
    from service.client.settings import ClientSettings

    environ = os.environ if environ is None else environ
    known = {name.upper() for name in (*Settings.model_fields, *ClientSettings.model_fields)}
    out = []
    for name in sorted(n for n in environ if n.upper().startswith(PREFIX)):
        rest = name.upper().removeprefix(PREFIX)
        if rest not in known:  # near on the part after the prefix, which every name shares
            near = difflib.get_close_matches(rest, known, n=1, cutoff=0.75)
            out.append(f"{name} (did you mean {PREFIX + near[0]}?)" if near else name)
    return out
