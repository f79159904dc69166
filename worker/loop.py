"""One worker process: take a task, run it, commit it; renew the lease and heartbeat meanwhile.

The loop stops when `stop` is set (SIGTERM): the task in hand is handed back at its next checkpoint
(between render chunks), so stopping never waits for a lease to lapse. Redis outages are ridden out
with backoff: nothing in the loop is lost while Redis restarts, because every task stays pending in
the stream (Redis persists the pending list) until its commit is acknowledged.
"""
from __future__ import annotations

import json
import logging
import os
import secrets
import socket
import threading
import time
import traceback

import redis

from service import keys
from service.heap import release_free_memory
from service.logging_setup import log_context
from service.metrics import MeteredQueue
from service.redis_conn import REDIS_DOWN, REDIS_REFUSES
from service.scheduling import PlanRefused
from worker import handlers
from worker.handlers import Abandon, Context, HandBack, JobInfo, load_job
from worker.queue import Clock, Delivery, SystemClock
from worker.scenes import SceneCache

log = logging.getLogger("tolfarm.worker")

# the task kinds that hold whole-image arrays (the merged pilot or final stage), after which the
# worker gives its free heap back to the OS (service.heap: an idle worker held 9 GB after a 4096^2 job)
WHOLE_IMAGE_KINDS = (keys.KIND_SCHEDULE, keys.KIND_VERIFY)

# Redis unreachable, refusing writes because it reached maxmemory (noeviction), or refusing this
# worker (REDIS_REFUSES: a password changed under it, an ACL user not allowed a command): either
# way the task in hand stays pending (it comes back after its lease; commits are idempotent), and
# the loop backs off and tries again instead of failing the task or dying (an ACL user without
# EVALSHA killed the worker with a traceback, and a pool restarted its children into it for ever).
REDIS_UNAVAILABLE = (*REDIS_DOWN, *REDIS_REFUSES, redis.OutOfMemoryError)

# A worker's state while Redis cannot take its work: unreachable, or at its maxmemory (writes
# refused; the heartbeat still gets through, queue.HEARTBEAT), told apart for the operator.
UNAVAILABLE_STATES = ("redis-down", "redis-full")


def _unavailable(exc: BaseException) -> str:
    return "redis-full" if isinstance(exc, redis.OutOfMemoryError) else "redis-down"


def consumer_name() -> str:
    """host:pid:random: unique even when a restarted process gets an old pid (the pending list
    must never confuse a new process with the dead one that held a task)."""
    return f"{socket.gethostname()}:{os.getpid()}:{secrets.token_hex(3)}"


class Worker:
    def __init__(self, r: redis.Redis, *, consumer: str | None = None, clock: Clock | None = None,
                 stop: threading.Event | None = None, lease_ms: int = keys.LEASE_MS,
                 block_ms: int = keys.BLOCK_MS, retention: int = keys.RETENTION):
        self.r = r
        self.consumer = consumer or consumer_name()
        self.clock = clock or SystemClock()
        self.stop = stop or threading.Event()
        self.lease_ms = lease_ms
        self.block_ms = block_ms
        # The queue counts commits, reclaims and failures in Redis for GET /metrics.
        self.queue = MeteredQueue(r, self.consumer, clock=self.clock, lease_ms=lease_ms,
                                  retention=retention)  # a job a worker finishes expires after it
        self.scenes = SceneCache(r)
        self._jobs: dict[str, JobInfo] = {}
        self._lock = threading.Lock()
        self.current: Delivery | None = None
        self.lease = 1  # last renewal result for `current` (see Queue.renew)
        self.tiles_done = 0
        self._beat_due = False  # a task ended: write the heartbeat with the next take
        self.state = "starting"
        self.started = self.clock.now()
        self.host, self.pid = socket.gethostname(), os.getpid()

    # --- main loop ---------------------------------------------------------------------------------
    def run(self, max_tasks: int | None = None, idle_exit: float | None = None) -> int:
        """Serve until `stop` is set (or max_tasks handled / idle for idle_exit seconds, for tests
        and benchmarks). Returns the number of tasks handled."""
        self.heartbeat()
        beat = threading.Thread(target=self._beat_loop, name="heartbeat", daemon=True)
        beat.start()
        handled, idle_since, delay = 0, time.monotonic(), keys.BACKOFF_BASE
        try:
            while not self.stop.is_set() and (max_tasks is None or handled < max_tasks):
                try:
                    if self.state == "starting" or self.state in UNAVAILABLE_STATES:
                        self.queue.ensure_groups()  # a Redis restarted without its AOF has none
                    if self.state != "idle":
                        # a new state shows with this take, not a heartbeat interval later: a worker
                        # that has not had a task yet read "starting" for up to 2 s
                        self._beat_due = True
                    self.state = "idle"
                    # the heartbeat after a task goes with the next take (one round trip)
                    status, self._beat_due = (self._status() if self._beat_due else None), False
                    d = self.queue.take(self.block_ms, heartbeat=status)
                except REDIS_UNAVAILABLE as exc:
                    self.state = _unavailable(exc)
                    log.warning("redis unreachable, full or refusing this worker (%s); retrying in %.2fs", exc, delay)
                    self.stop.wait(delay)
                    delay = min(delay * 2, keys.BACKOFF_CAP)
                    continue
                except redis.ResponseError as exc:
                    # NOGROUP: the groups are gone; UNBLOCKED: a stream was deleted while this
                    # worker waited on it (FLUSHALL, a Redis restarted without its AOF). Either
                    # way: recreate the groups and read again.
                    if "NOGROUP" not in str(exc) and "UNBLOCKED" not in str(exc):
                        raise
                    self.state = "starting"
                    continue
                if d is None:
                    delay = keys.BACKOFF_BASE
                    if idle_exit is not None and time.monotonic() - idle_since > idle_exit:
                        break
                    continue
                outcome = self.process(d)
                if outcome in UNAVAILABLE_STATES:  # lost or full mid-task: wait before the next
                    self.state = outcome
                    self.stop.wait(delay)
                    delay = min(delay * 2, keys.BACKOFF_CAP)
                else:
                    delay = keys.BACKOFF_BASE
                handled += 1
                idle_since = time.monotonic()
        finally:
            self.state = "stopped"
            self.stop.set()
            beat.join(timeout=5)
            self.heartbeat()
        return handled

    def process(self, d: Delivery) -> str:
        """Run one delivery to its end: commit, hand back, drop or fail. Returns what happened.
        Every log line meanwhile carries the job and task ids; one line says how it ended."""
        t0, wall0, cpu0 = time.monotonic(), time.time(), time.process_time()
        with log_context(job=d.job_id, task=d.task_id, kind=d.kind):
            outcome = self._process(d)
            # start/end (unix s) and this process's CPU seconds: bench/farm_scaling.py builds the
            # job's timeline and its load-independent critical path from these lines.
            log.info("task %s", outcome, extra={
                "outcome": outcome, "reclaimed": d.reclaimed, "seconds": round(time.monotonic() - t0, 3),
                "start": round(wall0, 4), "end": round(time.time(), 4),
                "cpu_seconds": round(time.process_time() - cpu0, 4)})
        return outcome

    def _process(self, d: Delivery) -> str:
        try:
            # "busy" goes with the start: the heartbeat sent with the take said "idle", and the
            # heartbeat thread's next one is up to 2 s away, longer than most tasks (a sweep saw
            # 134 of 151 samples of a busy worker read "idle", session 27)
            state, tries = self.queue.start(d, heartbeat=self._status(busy=d))
            if tries == 0:  # its job is finished or gone: nothing to render
                self.queue.drop(d)
                return "dropped"
            if tries > keys.MAX_DELIVERIES:
                return self.queue.fail(d, self._poison_message(d, tries), dead=True)
            with self._lock:
                self.current, self.lease, self.state = d, 1, "busy"
            try:
                outcome = handlers.HANDLERS[d.kind](self._context(), d)
                self.tiles_done += 1
                return outcome
            except HandBack:
                self.queue.hand_back(d)
                return "handed-back"
            except Abandon:
                return "abandoned"
            except PlanRefused as exc:
                return self.queue.fail(d, f"the scheduling stage refused the plan: {exc}", refused=True)
            except REDIS_UNAVAILABLE:
                raise
            except Exception as exc:  # a task error: counted against the task, never the loop
                log.exception("task %s/%s failed", d.job_id, d.task_id)
                return self.queue.fail(d, _error_text(exc))
        except REDIS_UNAVAILABLE as exc:
            # The entry stays pending and comes back after the lease; the commit is idempotent.
            log.warning("redis lost or full during task %s/%s (%s)", d.job_id, d.task_id, exc)
            return _unavailable(exc)
        finally:
            if d.kind in WHOLE_IMAGE_KINDS:
                release_free_memory()
            with self._lock:
                self.current = None
                if self.state == "busy":
                    self.state = "idle"
            self._beat_due = True  # GET /v1/workers shows each finished task at once (next take)

    def _poison_message(self, d: Delivery, tries: int) -> str:
        last = self.r.hget(keys.job_failures(d.job_id), d.task_id)
        errors = "; ".join(json.loads(last).values()) if last else "no error recorded (worker died or hung)"
        return f"delivered {tries} times without a commit (max {keys.MAX_DELIVERIES}): {errors}"

    # --- handler support ---------------------------------------------------------------------------
    def _context(self) -> Context:
        return Context(self.r, self.queue, self.scenes, self._job, self._checkpoint)

    def _job(self, job_id: str) -> JobInfo:
        if job_id not in self._jobs:
            if len(self._jobs) > 64:
                self._jobs.clear()
            self._jobs[job_id] = load_job(self.r, job_id)
        return self._jobs[job_id]

    def _checkpoint(self, d: Delivery, job_state: bool = True) -> None:
        """Between chunks: stop requested -> HandBack; committed elsewhere or job over (read from
        Redis if job_state) -> Abandon."""
        if self.stop.is_set():
            raise HandBack()
        if self.lease == -1:
            raise Abandon()
        if not job_state:
            return
        state = self.r.hget(keys.job(d.job_id), "state")
        if state is None or state.decode() in keys.TERMINAL:
            self.queue.drop(d)
            raise Abandon()

    # --- heartbeat thread --------------------------------------------------------------------------
    def _beat_loop(self) -> None:
        """Renew the current task's lease every lease/3 and publish the heartbeat, until stopped."""
        renew_every = self.lease_ms / 1000 / 3
        next_beat = 0.0
        while not self.stop.wait(min(renew_every, keys.HEARTBEAT_INTERVAL)):
            try:
                with self._lock:
                    d = self.current
                if d is not None:
                    self.lease = self.queue.renew(d)
                if time.monotonic() >= next_beat:
                    self.heartbeat()
                    next_beat = time.monotonic() + keys.HEARTBEAT_INTERVAL
            except REDIS_UNAVAILABLE:
                continue
            except Exception as exc:  # never let the lease thread die silently
                if isinstance(exc, redis.ResponseError) and "NOGROUP" in str(exc):
                    # a Redis restarted without its AOF lost the groups, and the task's entry with
                    # them: the main loop makes the groups again (a fault sweep saw this as a
                    # traceback at error level, session 26)
                    log.warning("lease renewal: Redis no longer has the consumer group (%s)", exc)
                else:
                    log.exception("heartbeat failed")

    def _status(self, busy: Delivery | None = None) -> str:
        """This worker's heartbeat: the JSON value of its keys.WORKERS field (busy: the delivery it
        is starting, before it is `current`)."""
        d = busy or self.current
        return json.dumps({"host": self.host, "pid": self.pid, "state": "busy" if busy else self.state,
                           "job": d.job_id if d else None, "task": d.task_id if d else None,
                           "last_heartbeat": self.clock.now(), "started": self.started,
                           "tiles_done": self.tiles_done})

    def heartbeat(self) -> None:
        """This worker's status to the farm (tolfarm workers, the metrics); also called through
        the kernels' warm-up (worker.main), before the loop runs. An outage skips a beat."""
        try:
            self.queue.heartbeat(self._status(), live=self.state != "stopped")
        except REDIS_UNAVAILABLE:
            pass


def _error_text(exc: BaseException) -> str:
    """One line for the job's error and the last frames of the traceback for the operator."""
    tb = traceback.extract_tb(exc.__traceback__)[-3:]
    where = " <- ".join(f"{os.path.basename(f.filename)}:{f.lineno} {f.name}" for f in reversed(tb))
    return f"{type(exc).__name__}: {exc} (at {where})"
