"""Farm metrics: counted in Redis by the workers, exported by the API at GET /metrics (Prometheus).

Nothing is counted in an API process: every number is read from Redis when Prometheus scrapes, so
any number of API processes behind a load balancer give the same answer, and restarting one loses
nothing. Two sides, one key layout (service/keys.py, "Metrics"):

- `MeteredQueue` (workers): the task queue of worker/queue.py, counting each commit (tasks, rays,
  latency from take to commit), each reclaimed task and each task failure in Redis.
- `FarmCollector` (API): a prometheus_client collector computing gauges (jobs by state, tasks queued
  and in flight, dead letters, workers, rays per second) and the workers' counters at scrape time.
"""
from __future__ import annotations

import logging
import time

import redis
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily

from service import keys
from service.jobs import JobStore
from service.redis_conn import REDIS_DOWN
from worker.queue import Clock, Delivery, Queue, SystemClock

log = logging.getLogger("tolfarm.metrics")

# Commit outcomes that stored a result (see Queue.commit); the others were no-ops.
COMMITTED = ("committed", "scheduling", "verifying", "done")
KINDS = (keys.KIND_PILOT, keys.KIND_SCHEDULE, keys.KIND_FINAL, keys.KIND_VERIFY)


def latency_bucket(seconds: float) -> int:
    """Index of the first bucket of keys.LATENCY_BUCKETS holding `seconds` (len(...) = +Inf)."""
    for i, upper in enumerate(keys.LATENCY_BUCKETS):
        if seconds <= upper:
            return i
    return len(keys.LATENCY_BUCKETS)


class MeteredQueue(Queue):
    """A worker's Queue that also counts what it commits. Counting is best effort: a Redis outage
    right after a commit loses that task's counts, never the task."""

    def __init__(self, r: redis.Redis, consumer: str, *, clock: Clock | None = None, **kw):
        super().__init__(r, consumer, clock=clock, **kw)
        self._started: tuple[str, float] | None = None  # (entry id, monotonic time) of the task in hand

    def start(self, d: Delivery, heartbeat: str | None = None) -> tuple[str, int]:
        self._started = (d.entry_id, time.monotonic())  # a worker holds one task at a time
        out = super().start(d, heartbeat)
        if d.reclaimed:
            self._count([("reclaimed", 1)])
        return out

    def commit(self, d: Delivery, stage: str, result: bytes, rays: int) -> str:
        out = super().commit(d, stage, result, rays)
        if out in COMMITTED:
            self._committed(d, int(rays))
        return out

    def queue_final(self, d: Delivery, priority: int, task_ids: list[str], predicted_rays: int,
                    predicted_error: float | None = None, verify: bool = False,
                    pilot_results: int | None = None, **writes) -> bool:
        ok = super().queue_final(d, priority, task_ids, predicted_rays, predicted_error, verify,
                                 pilot_results, **writes)
        if ok:
            self._committed(d, 0)
        return ok

    def queue_pilot(self, d: Delivery, priority: int, task_ids: list[str], pilot_results: int,
                    **writes) -> bool:
        ok = super().queue_pilot(d, priority, task_ids, pilot_results, **writes)
        if ok:
            self._committed(d, 0)
        return ok

    def queue_topup(self, d: Delivery, priority: int, task_ids: list[str], predicted_rays: int,
                    verdict: str, **writes) -> bool:
        ok = super().queue_topup(d, priority, task_ids, predicted_rays, verdict, **writes)
        if ok:
            self._committed(d, 0)
        return ok

    def fail(self, d: Delivery, error: str, *, dead: bool = False, refused: bool = False) -> str:
        out = super().fail(d, error, dead=dead, refused=refused)
        if out != "ignored":
            self._count([(f"failed:{d.kind}", 1)])
        return out

    def _committed(self, d: Delivery, rays: int) -> None:
        fields = [(f"committed:{d.kind}", 1)]
        if self._started is not None and self._started[0] == d.entry_id:
            seconds = time.monotonic() - self._started[1]
            fields += [(f"latency_bucket:{d.kind}:{latency_bucket(seconds)}", 1),
                       (f"latency_sum:{d.kind}", seconds)]
        if rays:
            fields.append(("rays", rays))
        self._count(fields, rays)

    def _count(self, fields: list[tuple[str, float]], rays: int = 0) -> None:
        try:
            pipe = self.r.pipeline(transaction=False)
            for name, value in fields:
                (pipe.hincrbyfloat if isinstance(value, float) else pipe.hincrby)(keys.METRICS, name, value)
            if rays:
                key = keys.rays_bucket(int(self.clock.now() // keys.RATE_BUCKET))
                pipe.incrby(key, rays)
                pipe.expire(key, keys.RATE_WINDOW + 2 * keys.RATE_BUCKET)
            pipe.execute()
        except REDIS_DOWN as exc:
            log.warning("metrics not counted (redis unreachable: %s)", exc)


class FarmCollector:
    """Reads the farm's state and counters from Redis on every `collect()` (one pipeline)."""

    def __init__(self, r: redis.Redis, clock: Clock | None = None):
        self.r = r
        self.clock = clock or SystemClock()

    def collect(self):
        now = self.clock.now()
        current = int(now // keys.RATE_BUCKET)
        window = range(current - keys.RATE_WINDOW // keys.RATE_BUCKET, current)  # complete buckets
        JobStore(self.r, clock=self.clock).prune_indexes()  # tolfarm_jobs counts the jobs not expired
        pipe = self.r.pipeline(transaction=False)
        for state in keys.STATES:
            pipe.zcard(keys.jobs_in_state(state))
        for s in keys.STREAMS:
            pipe.xlen(s)
            pipe.xpending(s, keys.GROUP)
        pipe.xlen(keys.DEAD_LETTER)
        pipe.hgetall(keys.BACKLOG_COUNTS)
        pipe.hgetall(keys.METRICS)
        pipe.mget([keys.rays_bucket(b) for b in window])
        replies = pipe.execute(raise_on_error=False)  # XPENDING on a stream without the group fails
        n = len(keys.STATES)
        by_state, queues = replies[:n], replies[n:n + 2 * len(keys.STREAMS)]
        dead, backlogs, counters, buckets = replies[n + 2 * len(keys.STREAMS):]
        backlogs = backlogs if isinstance(backlogs, dict) else {}

        jobs = GaugeMetricFamily("tolfarm_jobs", "Jobs by state (finished ones until they expire)",
                                 labels=["state"])
        for state, count in zip(keys.STATES, by_state):
            jobs.add_metric([state], _number(count))
        yield jobs

        queued = GaugeMetricFamily("tolfarm_tasks_queued", "Tasks waiting to be taken: in a stream, or in "
                                   "their job's backlog behind its window (fair share)", labels=["stream"])
        flight = GaugeMetricFamily("tolfarm_tasks_in_flight",
                                   "Tasks taken by a worker and not yet committed (XPENDING)",
                                   labels=["stream"])
        for i, s in enumerate(keys.STREAMS):
            length, pending = _number(queues[2 * i]), queues[2 * i + 1]
            taken = pending.get("pending", 0) if isinstance(pending, dict) else 0  # NOGROUP: none
            name = s.rsplit(":", 1)[-1]
            held = _number(backlogs.get(s.encode(), 0))
            queued.add_metric([name], max(length - taken, 0) + max(held, 0))
            flight.add_metric([name], taken)
        yield queued
        yield flight

        yield GaugeMetricFamily("tolfarm_dead_letters", "Tasks in the dead-letter stream",
                                value=_number(dead))

        workers = GaugeMetricFamily("tolfarm_workers", "Workers by heartbeat state", labels=["state"])
        states: dict[str, int] = {}
        for w in JobStore(self.r).workers():
            states[w.get("state", "unknown")] = states.get(w.get("state", "unknown"), 0) + 1
        for state in keys.WORKER_STATES:
            workers.add_metric([state], states.pop(state, 0))
        for state, count in states.items():
            workers.add_metric([state], count)
        yield workers

        rays = sum(_number(b) for b in buckets if b is not None)
        yield GaugeMetricFamily("tolfarm_rays_per_second",
                                f"Rays committed per second over the last {keys.RATE_WINDOW} s",
                                value=rays / keys.RATE_WINDOW)

        c = {k.decode(): v.decode() for k, v in (counters if isinstance(counters, dict) else {}).items()}
        yield CounterMetricFamily("tolfarm_rays", "Rays traced in committed tasks",
                                  value=_number(c.get("rays", 0)))
        yield CounterMetricFamily("tolfarm_tasks_reclaimed", "Tasks taken over after their lease lapsed",
                                  value=_number(c.get("reclaimed", 0)))
        done = CounterMetricFamily("tolfarm_tasks_committed", "Tasks committed, by kind", labels=["kind"])
        failed = CounterMetricFamily("tolfarm_task_failures", "Task errors (retried or dead-lettered)",
                                     labels=["kind"])
        latency = HistogramMetricFamily("tolfarm_task_latency_seconds",
                                        "Seconds from a worker taking a task to its commit",
                                        labels=["kind"])
        for kind in KINDS:
            done.add_metric([kind], _number(c.get(f"committed:{kind}", 0)))
            failed.add_metric([kind], _number(c.get(f"failed:{kind}", 0)))
            cumulative, rows = 0, []
            for i, upper in enumerate(keys.LATENCY_BUCKETS + (float("inf"),)):
                cumulative += _number(c.get(f"latency_bucket:{kind}:{i}", 0))
                rows.append(("+Inf" if upper == float("inf") else repr(upper), cumulative))
            latency.add_metric([kind], rows, float(c.get(f"latency_sum:{kind}", 0.0)))
        yield done
        yield failed
        yield latency


def _number(v) -> int:
    """A Redis integer reply (int or bytes); 0 for a missing key or an error reply."""
    if isinstance(v, (bytes, str)):
        return int(float(v))
    return v if isinstance(v, int) else 0
