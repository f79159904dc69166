"""Jobs and scenes in Redis, as the API sees them: create, read, list, cancel, retry.

All state lives in Redis (service/keys.py lists the keys), so API processes are interchangeable and
can be restarted at any time. Multi-key changes go through the scripts of worker/lua.py.
"""
from __future__ import annotations

import json
import uuid
from dataclasses import dataclass
from typing import Callable

import redis

from renderer.scene import Scene, canonical_json, scene_hash
from service import keys
from service.assembly import Results, read_results
from service.capacity import job_bytes
from service.jobspec import JobSpec
from service.scheduling import TaskSpec
from worker.queue import Clock, Queue

# Job hash fields that are numbers (everything else is text).
INT_FIELDS = ("width", "height", "priority", "pilot_total", "pilot_done", "pilot_rays", "pilot_rounds", "final_total",
              "final_done", "final_rays", "final_predicted_rays", "in_queue")
FLOAT_FIELDS = ("created", "started", "pilot_finished", "scheduled", "finished", "predicted_error")


@dataclass(frozen=True)
class Job:
    """A snapshot of one job hash, decoded."""

    id: str
    fields: dict

    @property
    def state(self) -> str:
        return self.fields["state"]

    @property
    def spec(self) -> JobSpec:
        return JobSpec.model_validate_json(self.fields["spec"])

    def get(self, name: str, default=None):
        return self.fields.get(name, default)


class InFlightFull(Exception):
    """The owner already has `in_flight` unfinished jobs, and `limit` is allowed."""

    def __init__(self, in_flight: int, limit: int):
        super().__init__(f"{in_flight} jobs in flight, limit {limit}")
        self.in_flight, self.limit = in_flight, limit


class RetryRaced(Exception):
    """The job failed anew between each of a retry's reads and its script (RETRY_READS times):
    nothing changed, and a retry now acts on its latest failure."""


def decode_job(job_id: str, raw: dict[bytes, bytes]) -> Job:
    f: dict = {k.decode(): v.decode() for k, v in raw.items()}
    for k in INT_FIELDS:
        if k in f:
            f[k] = int(f[k])
    for k in FLOAT_FIELDS:
        if k in f:
            f[k] = float(f[k])
    return Job(job_id, f)


# Reads of a job a retry makes before it gives up on a job that fails again between each read and
# the script (it cannot, without another retry in between; a bound all the same).
RETRY_READS = 3


class JobStore:
    def __init__(self, r: redis.Redis, *, clock: Clock | None = None, retention: int = keys.RETENTION):
        self.r = r
        self.queue = Queue(r, "api", clock=clock, retention=retention)

    # --- scenes ------------------------------------------------------------------------------------
    def put_scene(self, scene: Scene) -> str:
        """Store a validated scene under its content hash; returns the id (idempotent)."""
        sid = scene_hash(scene)
        self.r.set(keys.scene(sid), canonical_json(scene), ex=keys.SCENE_RETENTION)
        return sid

    def scene_json(self, scene_id: str) -> bytes | None:
        """The stored scene, refreshing its retention (a job is about to use it)."""
        raw = self.r.get(keys.scene(scene_id))
        if raw is not None:
            self.r.expire(keys.scene(scene_id), keys.SCENE_RETENTION)
        return raw

    # --- jobs --------------------------------------------------------------------------------------
    def create(self, spec: JobSpec, scene_id: str, width: int, height: int,
               pilot: list[TaskSpec], owner: str = "", max_in_flight: int = 0) -> str:
        """Write the pilot task specs, then the job and its queue entries in one script, which
        first checks that `owner` has fewer than `max_in_flight` (0: no limit) unfinished jobs and
        raises InFlightFull otherwise: the check and the admission cannot be interleaved."""
        self.prune_indexes()  # the indexes stay bounded on a farm nobody lists or scrapes
        job_id = uuid.uuid4().hex
        ids = [f"p{i}" for i in range(len(pilot))]
        # MULTI: the specs and their provisional TTL (keys.SUBMIT_TTL) land together, so an API
        # killed before CREATE_JOB leaks nothing; CREATE_JOB removes the TTL
        pipe = self.r.pipeline(transaction=True)
        for i in range(0, len(pilot), 256):
            pipe.hset(keys.job_tasks(job_id), mapping={ids[j]: pilot[j].pack()
                                                       for j in range(i, min(i + 256, len(pilot)))})
        pipe.expire(keys.job_tasks(job_id), keys.SUBMIT_TTL)
        pipe.execute()
        fields = {"spec": spec.stored(scene_id).model_dump_json(), "scene_id": scene_id,
                  "width": width, "height": height, "priority": spec.priority, "owner": owner,
                  "pilot_total": len(pilot), "pilot_done": 0, "pilot_rays": 0,
                  # its share of keys.MEM_RESERVED while it is unfinished (service.capacity)
                  "reserve": job_bytes(width, height)}
        pairs = [x for kv in fields.items() for x in kv]
        outcome, n = self.queue.job_script(
            "CREATE_JOB", job_id, [keys.stream(spec.priority), keys.JOBS, keys.in_flight(owner)],
            [int(max_in_flight), len(fields), *pairs, *ids])
        if outcome == b"full":
            raise InFlightFull(int(n), max_in_flight)
        return job_id

    def in_flight(self, owner: str, limit: int) -> int:
        """How many unfinished jobs `owner` has (exact up to `limit`: O(1) below it)."""
        return int(self.queue.script("IN_FLIGHT", [keys.in_flight(owner)], [keys.PREFIX, int(limit)]))

    def get(self, job_id: str) -> Job | None:
        raw = self.r.hgetall(keys.job(job_id))
        return decode_job(job_id, raw) if raw else None

    def prune_indexes(self) -> int:
        """Take expired jobs' ids out of the job indexes (keys.JOBS_EXPIRY); returns how many.
        Housekeeping: skipped while Redis is at its maxmemory (its re-scoring writes)."""
        try:
            return int(self.queue.script("PRUNE_INDEXES", [], [keys.PREFIX, repr(self.queue.clock.now()),
                                                               keys.PRUNE_BATCH]))
        except redis.OutOfMemoryError:
            return 0

    def list(self, state: str | None, offset: int, limit: int) -> tuple[list[Job], int]:
        """A page of jobs, newest first, optionally in one state; and how many there are in all.
        Ids whose job hash expired are removed from the indexes on the way."""
        self.prune_indexes()
        index = keys.jobs_in_state(state) if state else keys.JOBS
        total = self.r.zcard(index)
        ids = [i.decode() for i in self.r.zrevrange(index, offset, offset + limit - 1)]
        pipe = self.r.pipeline(transaction=False)
        for i in ids:
            pipe.hgetall(keys.job(i))
        jobs, gone = [], []
        for i, raw in zip(ids, pipe.execute()):
            (jobs.append(decode_job(i, raw)) if raw else gone.append(i))
        if gone:
            self._unindex(gone)
            total -= len(gone)
        return jobs, total

    def _unindex(self, ids: list) -> None:
        """Take ids whose job hash is gone out of every job index."""
        pipe = self.r.pipeline(transaction=False)
        for index in (keys.JOBS, keys.JOBS_EXPIRY, *map(keys.jobs_in_state, keys.STATES)):
            pipe.zrem(index, *ids)
        pipe.execute()

    def index_finished(self, batch: int = 1000) -> int:
        """Give each finished job its place in keys.JOBS_EXPIRY where it has none (jobs finished
        before it existed: their ids would stay in the indexes for good), and take the ids whose
        keys are gone out of the indexes; returns how many were gone. Run at the API's start, in
        batches (ZSCAN), so it blocks Redis for no longer than one batch."""
        gone = 0
        for state in keys.TERMINAL:
            cursor = 0
            while True:
                cursor, members = self.r.zscan(keys.jobs_in_state(state), cursor, count=batch)
                ids = [m for m, _ in members]
                pipe = self.r.pipeline(transaction=False)
                for i in ids:
                    pipe.ttl(keys.job(i.decode()))
                ttls = pipe.execute() if ids else []
                dead = [i for i, t in zip(ids, ttls) if t == -2]
                now = self.queue.clock.now()
                expiring = {i: now + t for i, t in zip(ids, ttls) if t > 0}
                if dead:
                    self._unindex(dead)
                    gone += len(dead)
                if expiring:
                    try:
                        self.r.zadd(keys.JOBS_EXPIRY, expiring, nx=True)
                    except redis.OutOfMemoryError:  # housekeeping: the next start does it
                        pass
                if cursor == 0:
                    break
        return gone

    def cancel(self, job_id: str, token: str | None = None) -> tuple[bool, str | None]:
        """Cancel a job that has not finished. Returns (cancelled, state before); state None if the
        job does not exist. Its queued and pending tasks are released at once (`release`), its
        task specs, results, plan and image deleted (TRANSITION: the room a 507 asks to free); its
        record (the job hash) expires after the retention. token: this request's (default: a new
        one), so that the script run again after a lost reply answers as it did (worker/lua.py)."""
        ok, old = self.queue.job_script("TRANSITION", job_id, [], [
            keys.CANCELLED, ",".join(s for s in keys.STATES if s not in keys.TERMINAL), token or uuid.uuid4().hex])
        if ok:
            self.release(job_id)
        return bool(ok), (old.decode() if old else None)

    def release(self, job_id: str, state: str = keys.CANCELLED) -> int:
        """Acknowledge and delete the stream entries of a job finished in `state` (Queue.release_job)."""
        return self.queue.release_job(job_id, state)

    def retry(self, job_id: str, max_in_flight: int = 0, token: str | None = None,
              admit: Callable[[Job], None] | None = None) -> tuple[bool, str | None]:
        """Re-queue a failed job's missing tasks in the stage it failed in; committed results stay.
        Returns (retried, state before). Raises InFlightFull if its owner already has
        max_in_flight (0: no limit) unfinished jobs, checked in the script that re-admits it, and
        RetryRaced if the job failed anew after each of RETRY_READS reads. admit(job): called
        with the failed job before anything changes; raises to refuse it (the API's memory
        admission). token: as cancel's."""
        token = token or uuid.uuid4().hex
        for _ in range(RETRY_READS):
            job = self.get(job_id)
            if job is None:
                return False, None
            stage, kind, stream, ids = self._missing(job)
            failure = ""
            if job.state == keys.FAILED:
                if admit is not None:
                    admit(job)
                # its entries, where the failing worker's release did not take them (it died first)
                self.release(job_id, keys.FAILED)
                failure = str(job.get("failed_times", 0))  # of the read the ids come from
            # a job that is not failed is refused by the script (which first answers a request it
            # has run already, by its token); one that failed after this read is read again
            ok, old = self.queue.job_script("RETRY", job_id, [stream], [
                stage, kind, int(max_in_flight), token, failure, *ids])
            if ok == 2:
                raise InFlightFull(int(old), max_in_flight)
            if ok != 3:
                return bool(ok), (old.decode() if old else None)
        raise RetryRaced(job_id)

    def _missing(self, job: Job) -> tuple[str, str, str, list[str]]:
        """(the stage to retry, task kind, stream, task ids) of a failed job's missing tasks."""
        stage = job.get("stage", keys.PILOT)
        if stage == keys.SCHEDULING:
            return stage, keys.KIND_SCHEDULE, keys.CONTROL_STREAM, [keys.schedule_task_id(job.get("pilot_rounds", 1))]
        if stage == keys.VERIFYING:  # the job's state goes back to final, its stage stays
            return keys.FINAL, keys.KIND_VERIFY, keys.CONTROL_STREAM, [keys.VERIFY_TASK_ID]
        done = {k.decode() for k in self.r.hkeys(keys.job_results(job.id))}
        prefix, total = ("p", job.get("pilot_total", 0)) if stage == keys.PILOT else ("f", job.get("final_total", 0))
        ids = [f"{prefix}{i}" for i in range(total) if f"{prefix}{i}" not in done]
        kind = keys.KIND_PILOT if stage == keys.PILOT else keys.KIND_FINAL
        return stage, kind, keys.stream(job.get("priority", keys.PRIORITY_DEFAULT)), ids

    def results(self, job_id: str, stage: str | None = None, since: int = 0) -> Results:
        """The job's committed (task id, result value) pairs, in merge order, their values fetched
        as they are iterated (service.assembly.read_results)."""
        return read_results(self.r, job_id, stage, since)

    def plan(self, job_id: str) -> dict[str, bytes]:
        return {k.decode(): v for k, v in self.r.hgetall(keys.job_plan(job_id)).items()}

    def workers(self) -> list[dict]:
        """Heartbeats of all workers (consumer name added), forgetting those silent for too long."""
        out, forget = [], []
        now = self.queue.clock.now()
        for name, raw in self.r.hgetall(keys.WORKERS).items():
            try:
                status = json.loads(raw)
                age = now - float(status["last_heartbeat"])
            except (ValueError, KeyError, TypeError):
                forget.append(name)
                continue
            if age > keys.WORKER_FORGET_AFTER:
                forget.append(name)
                continue
            status["name"] = name.decode()
            status["heartbeat_age"] = age
            if age > keys.WORKER_LOST_AFTER and status.get("state") not in keys.WORKER_ENDED:
                status["state"] = "lost"
            out.append(status)
        if forget:
            self.r.hdel(keys.WORKERS, *forget)
            self.r.zrem(keys.WORKERS_LIVE, *forget)
        # a worker killed without its "stopped" heartbeat leaves its live entry: out of the
        # window's count once it is WORKER_LOST_AFTER old, dropped here once forgotten
        self.r.zremrangebyscore(keys.WORKERS_LIVE, "-inf", now - keys.WORKER_FORGET_AFTER)
        return sorted(out, key=lambda s: s["name"])
