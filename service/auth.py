"""Who may call the API and what they may see: bearer tokens, ownership, the loopback rule.

With `TOLFARM_API_TOKENS` set, every endpoint but /healthz needs `Authorization: Bearer <token>`
(401 otherwise), and each job and scene belongs to the token's owner name: another owner's job is
answered 404, exactly like a job that does not exist, so ids cannot be probed. Without tokens the
owner is "" for everyone and the API may only bind to a loopback address unless the operator says
`--insecure-no-auth` (`check_bind`).

Ownership is recorded, never inferred from the request: a job hash carries an `owner` field, and a
scene uploaded by owner o is stored under `scene_id_for(o, content hash)`, so equal scenes of two
owners are two keys and a scene id proves nothing by itself (`owns_scene` recomputes it).
"""
from __future__ import annotations

import hashlib
import hmac
import ipaddress
import re
from typing import Annotated

from fastapi import Depends
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service import keys
from service.deps import SettingsDep
from service.errors import ApiError, responses
from service.jobs import InFlightFull, Job, JobStore

bearer = HTTPBearer(auto_error=False, description="one of TOLFARM_API_TOKENS (when it is set)")


async def require_token(settings: SettingsDep,
                        cred: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]) -> str:
    """The caller's owner name; 401 without a valid bearer token when tokens are configured.
    `async` though it awaits nothing: a few digest comparisons, cheaper on the event loop than the
    thread-pool round trip FastAPI gives a sync dependency on every request."""
    tokens = settings.tokens()
    if not tokens:
        return ""
    if cred is None:
        raise ApiError(401, "this API needs an `Authorization: Bearer <token>` header",
                       headers={"WWW-Authenticate": "Bearer"})
    owner = None
    for token, name in tokens.items():  # compare with every token: the time says nothing
        if hmac.compare_digest(token.encode(), cred.credentials.encode()):
            owner = name
    if owner is None:
        raise ApiError(401, "the bearer token is not one of this API's tokens",
                       headers={"WWW-Authenticate": 'Bearer error="invalid_token"'})
    return owner


Owner = Annotated[str, Depends(require_token)]

# APIRouter(..., **PROTECTED): every route of the router needs the token (even those that do not
# ask for the owner) and declares the answers any of them can give without one or without Redis.
PROTECTED = {"dependencies": [Depends(require_token)], "responses": responses(401, 503)}


def owned_job(store: JobStore, job_id: str, owner: str) -> Job:
    """The job if it exists and belongs to `owner`; 404 (the same answer) otherwise."""
    job = store.get(job_id) if re.fullmatch(keys.JOB_ID, job_id) else None
    if job is None or job.get("owner", "") != owner:
        raise no_job(job_id, store.queue.retention)
    return job


def no_job(job_id: str, retention: float) -> ApiError:
    """The 404 of a job id: the same for a job never made, another owner's and one whose
    retention has passed. It said 'no job X' alone, so a user back for a job finished a week
    ago read it as a mistyped id; the retention tells them what became of it."""
    return ApiError(404, f"no job {job_id} (a finished job is kept {span(retention)} after it ends)")


def span(seconds: float) -> str:
    """A retention for a person to read: '7 days', '1 hour', '90 s'."""
    for unit, length in (("day", 86400), ("hour", 3600), ("minute", 60)):
        if seconds >= length:
            n = float(f"{seconds / length:.3g}")
            return f"{n:g} {unit}{'' if n == 1 else 's'}"
    return f"{seconds:g} s"


def owned_page(store: JobStore, owner: str, state: str | None, offset: int,
               limit: int) -> tuple[list[Job], int]:
    """A page of `owner`'s jobs, newest first, and how many they have. Without tokens (owner "")
    every job is the caller's and the store pages directly; with tokens the index is filtered by
    the jobs' owner field: O(jobs retained) per call, which a farm's retention keeps bounded."""
    if not owner:
        return store.list(state, offset, limit)
    store.prune_indexes()
    index = keys.jobs_in_state(state) if state else keys.JOBS
    mine = [i for i, o in _owners(store, store.r.zrevrange(index, 0, -1)) if o == owner]
    page = [store.get(i) for i in mine[offset:offset + limit]]
    return [j for j in page if j is not None], len(mine)


def check_in_flight(store: JobStore, owner: str, limit: int) -> None:
    """429 when the owner already has `limit` unfinished jobs: the early, cheap refusal before a
    scene is imported. The binding check is JobStore.create's, atomic with the admission."""
    n = store.in_flight(owner, limit)
    if n >= limit:
        raise in_flight_refusal(InFlightFull(n, limit))


def in_flight_refusal(full: InFlightFull) -> ApiError:
    return ApiError(429, f"{full.in_flight} of your jobs are unfinished, the limit is {full.limit}: "
                         "wait for one to finish or cancel one", jobs_in_flight=full.in_flight,
                    limit=full.limit, headers={"Retry-After": "10"})


def _owners(store: JobStore, ids: list[bytes]) -> list[tuple[str, str | None]]:
    pipe = store.r.pipeline(transaction=False)
    for i in ids:
        pipe.hget(keys.job(i.decode()), "owner")
    return [(i.decode(), None if o is None else o.decode()) for i, o in zip(ids, pipe.execute())]


def scene_id_for(owner: str, content_hash: str) -> str:
    """The id of a scene with this content hash uploaded by `owner`: the hash itself without
    tokens, else a digest of owner and hash (64 hex digits either way)."""
    if not owner:
        return content_hash
    return hashlib.sha256(f"{owner}\x00{content_hash}".encode()).hexdigest()


def owns_scene(owner: str, scene_id: str, stored: bytes) -> bool:
    """Whether the stored scene (canonical JSON, renderer.scene.canonical_json) under `scene_id`
    is the owner's: its id must be the one `owner` would have been given."""
    return scene_id_for(owner, hashlib.sha256(stored).hexdigest()) == scene_id


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def check_bind(host: str, has_tokens: bool, insecure_no_auth: bool) -> str:
    """The line the API logs at start about access; ValueError if the address is refused: without
    tokens only a loopback address, unless `insecure_no_auth` says the operator means it."""
    if has_tokens:
        return f"API tokens configured: every endpoint but /healthz needs a bearer token ({host})"
    if is_loopback(host):
        return (f"no API tokens configured (TOLFARM_API_TOKENS): anyone on this host can use the "
                f"API, so it binds to loopback only ({host})")
    if insecure_no_auth:
        return (f"WARNING: no API tokens configured and binding to {host} with --insecure-no-auth: "
                "anyone who can reach this address can submit and read jobs")
    raise ValueError(f"refusing to bind to {host} without API tokens: set TOLFARM_API_TOKENS, bind "
                     "to 127.0.0.1, or pass --insecure-no-auth")
