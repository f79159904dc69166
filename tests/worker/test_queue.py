"""Queue semantics against a real redis-server: priorities, leases, reclaim, idempotent commits,
dead letters, hand-back, cancel, retry, and the exactly-once scheduling transition."""
from __future__ import annotations

import numpy as np
import pytest

from renderer.accum import SampleSums
from service import keys
from service.assembly import pack_result
from service.jobs import JobStore
from service.jobspec import JobSpec
from service.scheduling import TaskSpec
from worker.loop import Worker
from worker.queue import Queue

SCENE_ID = "0" * 64


class ManualClock:
    def __init__(self, t: float = 1000.0):
        self.t = t

    def now(self) -> float:
        return self.t


def one_pixel_tasks(n: int) -> list[TaskSpec]:
    return [TaskSpec(np.array([i], np.int64), np.zeros(1, np.int64), np.ones(1, np.int64)) for i in range(n)]


def make_job(store: JobStore, n_tasks: int = 2, priority: int = 5) -> str:
    spec = JobSpec(scene_id=SCENE_ID, spp=2, pilot={"spp": 1}, priority=priority)
    return store.create(spec, SCENE_ID, n_tasks, 1, one_pixel_tasks(n_tasks))


def result(pixel: int, rays: int = 7) -> bytes:
    s = SampleSums.zeros(1)
    s.count[:] = 1
    s.rays[:] = rays
    s.sum_rgb[:] = 0.5
    return pack_result(np.array([pixel]), s, None)


@pytest.fixture
def clock():
    return ManualClock()


@pytest.fixture
def store(r, clock):
    s = JobStore(r, clock=clock, retention=60)
    s.queue.ensure_groups()
    return s


def queue(r, name, clock, **kw) -> Queue:
    return Queue(r, name, clock=clock, lease_ms=1000, **kw)


def take_started(q: Queue):
    d = q.take(block_ms=0)
    assert d is not None
    state, tries = q.start(d)
    return d, state, tries


def test_higher_priority_is_taken_first(r, store, clock):
    low = make_job(store, 2, priority=1)
    high = make_job(store, 2, priority=8)
    q = queue(r, "w1", clock)
    order = [q.take(block_ms=0).job_id for _ in range(4)]
    assert order == [high, high, low, low]
    assert q.take(block_ms=0) is None


def test_jobs_of_one_priority_take_turns_a_window_at_a_time(r, store, clock):
    """Fair share within a priority: a big job has at most QUEUE_WINDOW_MIN (no workers yet)
    tasks in its stream, the rest in its backlog; each commit lets one more in, behind the other
    jobs' entries. A small job queued after the big one waits for one window of it, not all of it."""
    w = keys.QUEUE_WINDOW_MIN
    big = make_job(store, 5 * w)
    small = make_job(store, 3)
    assert r.xlen(keys.stream(5)) == w + 3 and r.llen(keys.job_backlog(big)) == 4 * w
    assert r.hget(keys.BACKLOG_COUNTS, keys.stream(5)) == str(4 * w).encode()
    q = queue(r, "w1", clock)
    order = []
    while (d := q.take(block_ms=0)) is not None:
        if d.kind == keys.KIND_SCHEDULE:  # a job whose pilot is done: its scheduling task, left alone
            continue
        q.start(d)
        order.append((d.job_id, d.task_id))
        assert q.commit(d, "pilot", result(0), 1) in ("committed", "scheduling")
    assert [j for j, _ in order[:w + 3]] == [big] * w + [small] * 3  # the small job's after one window
    big_tasks = [t for j, t in order if j == big]
    assert big_tasks == [f"p{i}" for i in range(5 * w)]  # a job's own tasks keep their order
    assert store.get(big).state == store.get(small).state == "scheduling"
    assert r.llen(keys.job_backlog(big)) == 0 and r.hget(keys.BACKLOG_COUNTS, keys.stream(5)) == b"0"


def test_owners_take_turns_a_burst_of_one_tokens_jobs_does_not_hold_back_anothers(r, store, clock):
    """The window is an owner's, shared by its jobs with tasks queued (at least one each): with a
    window a job, alice's burst of 10 jobs took 10 turns to bob's 1, and bob's job, submitted just
    after hers, had its first task taken 81st and was done last, 352nd of 352. Now bob's 8 entries
    stand against alice's 10 (one a job): his first is taken after her first windows (27th) and
    his job is done by the 100th; each job's own tasks keep their order, and nothing is left in
    the owners' sets once the tasks are done."""
    spec = JobSpec(scene_id=SCENE_ID, spp=2, pilot={"spp": 1})
    alice = [store.create(spec, SCENE_ID, 32, 1, one_pixel_tasks(32), owner="alice") for _ in range(10)]
    bob = store.create(spec, SCENE_ID, 32, 1, one_pixel_tasks(32), owner="bob")
    q = queue(r, "w1", clock)
    order = []
    while (d := q.take(block_ms=0)) is not None:
        if d.kind == keys.KIND_SCHEDULE:
            continue
        q.start(d)
        order.append((d.job_id, d.task_id))
        q.commit(d, "pilot", result(0), 1)
    jobs = [j for j, _ in order]
    assert len(order) == 11 * 32 and jobs.index(bob) < 30
    assert len(jobs) - jobs[::-1].index(bob) <= 100  # bob's last task
    for job in alice + [bob]:
        assert [t for j, t in order if j == job] == [f"p{i}" for i in range(32)]
    assert store.get(bob).state == "scheduling" and all(store.get(j).state == "scheduling" for j in alice)
    assert r.keys(keys.active_jobs(keys.stream(5), "*")) == []


def test_a_jobs_end_takes_it_out_of_its_owners_window(r, store, clock):
    """A cancelled job no longer shares its owner's window: the owner's next job gets all of it."""
    spec = JobSpec(scene_id=SCENE_ID, spp=2, pilot={"spp": 1})
    first = store.create(spec, SCENE_ID, 20, 1, one_pixel_tasks(20), owner="alice")
    assert r.smembers(keys.active_jobs(keys.stream(5), "alice")) == {first.encode()}
    assert store.cancel(first)[0]
    assert r.smembers(keys.active_jobs(keys.stream(5), "alice")) == set()
    second = store.create(spec, SCENE_ID, 20, 1, one_pixel_tasks(20), owner="alice")
    assert r.xlen(keys.stream(5)) == keys.QUEUE_WINDOW_MIN and r.llen(keys.job_backlog(second)) == 20 - keys.QUEUE_WINDOW_MIN


def test_the_window_grows_with_the_workers_and_a_finished_job_drops_its_backlog(r, store, clock):
    """QUEUE_WINDOW_PER_WORKER entries per live worker (so every worker has a next task of a lone
    job queued): not per stopped worker, nor per one silent for WORKER_LOST_AFTER, whose
    heartbeats keys.WORKERS keeps for GET /v1/workers (a QA sweep: 6 restarts made the window 12).
    A job that ends (here: cancelled) leaves no backlog behind."""
    for i in range(6):
        queue(r, f"w{i}", clock).heartbeat('{"state": "idle"}')
    for i in range(3):
        queue(r, f"stopped{i}", clock).heartbeat('{"state": "stopped"}', live=False)
    queue(r, "lost", ManualClock(clock.now() - keys.WORKER_LOST_AFTER - 1)).heartbeat('{"state": "busy"}')
    assert r.hlen(keys.WORKERS) == 10
    n = keys.QUEUE_WINDOW_PER_WORKER * 6
    job = make_job(store, n + 5)
    assert r.xlen(keys.stream(5)) == n and r.llen(keys.job_backlog(job)) == 5
    assert store.cancel(job) == (True, "queued")
    assert not r.exists(keys.job_backlog(job)) and r.hget(keys.BACKLOG_COUNTS, keys.stream(5)) == b"0"
    assert queue(r, "w1", clock).take(block_ms=0) is None


def test_a_second_commit_of_a_reclaimed_task_lets_no_extra_task_in(r, store, clock):
    """Only an entry's first removal frees its place: a task committed twice (its lease lapsed,
    another worker took it over) leaves the window as it was."""
    w = keys.QUEUE_WINDOW_MIN
    job, (slow, d), (fast, d2) = lapsed_and_reclaimed(r, store, clock, w + 4)
    assert d2.task_id == d.task_id
    assert fast.commit(d2, "pilot", result(0), 1) == "committed"
    assert slow.commit(d, "pilot", result(0), 1) == "duplicate"
    assert r.xlen(keys.stream(5)) == w and r.llen(keys.job_backlog(job)) == 3
    assert store.get(job).get("in_queue") == w


def test_blocking_take_wakes_on_enqueue_and_keeps_highest(r, store, clock):
    q = queue(r, "w1", clock)
    assert q.take(block_ms=50) is None  # bounded wait on an empty farm
    make_job(store, 1, priority=2)
    job = make_job(store, 1, priority=7)
    d = q.take(block_ms=50)
    assert d.job_id == job


def test_commit_counts_once_and_last_pilot_starts_scheduling(r, store, clock):
    job = make_job(store, 2)
    q = queue(r, "w1", clock)
    d1, state, tries = take_started(q)
    assert (state, tries) == ("pilot", 1)
    assert store.get(job).state == "pilot"
    assert q.commit(d1, "pilot", result(0), 7) == "committed"
    assert q.commit(d1, "pilot", result(0), 7) == "duplicate"  # a second commit of the same task
    j = store.get(job)
    assert (j.get("pilot_done"), j.get("pilot_rays")) == (1, 7)
    d2, _, _ = take_started(q)
    assert q.commit(d2, "pilot", result(1), 5) == "scheduling"
    j = store.get(job)
    assert j.state == "scheduling" and j.get("pilot_rays") == 12
    sched = q.take(block_ms=0)
    assert (sched.stream, sched.kind, sched.task_id) == (keys.CONTROL_STREAM, "schedule", "s")
    assert q.pending(keys.stream(5)) == []  # acknowledged entries leave the pending list


def test_start_returns_the_spec_in_its_round_trip_even_after_a_script_flush(r, store, clock):
    """START and the task spec travel in one round trip (a pipeline with a hand-made EVALSHA);
    a Redis that lost its scripts (restarted, SCRIPT FLUSH) gets START loaded again."""
    job = make_job(store, 2)
    q = queue(r, "w1", clock)
    d = q.take(block_ms=0, heartbeat='{"state": "idle"}')  # the heartbeat rides with the take
    assert r.hget(keys.WORKERS, "w1") == b'{"state": "idle"}'
    r.script_flush()
    assert q.start(d) == ("pilot", 1)
    assert TaskSpec.unpack(q.task_spec(d)).pixels.tolist() == [int(d.task_id[1:])]
    r.hset(keys.job_tasks(job), d.task_id, b"changed")
    assert q.task_spec(d) != b"changed"  # the spec START fetched, no second read
    d2 = q.take(block_ms=0)
    assert q.task_spec(d2) == r.hget(keys.job_tasks(job), d2.task_id)  # not started: read now


def test_lease_renewal_and_reclaim_after_lapse(r, store, clock):
    make_job(store, 1)
    w1, w2 = queue(r, "w1", clock), queue(r, "w2", clock)
    d, _, _ = take_started(w1)
    assert w2.reclaim() is None  # lease still fresh
    w1.age_entry(d, 5000)  # the lease lapsed (w1 stopped renewing)
    assert w1.renew(d) == 1  # ... unless w1 renews first: idle back to 0
    assert w2.reclaim() is None
    w1.age_entry(d, 5000)
    d2 = w2.reclaim()
    assert d2 is not None and d2.reclaimed and d2.task_id == d.task_id
    assert w1.renew(d) == 0  # w1 learns it lost the lease
    assert w2.renew(d2) == 1
    assert w2.start(d2)[1] == 2  # second delivery
    assert w2.commit(d2, "pilot", result(0), 1) == "scheduling"
    assert w2.renew(d2) == -1  # committed: nothing to renew


def test_take_runs_reclaim_on_its_clock(r, store, clock):
    make_job(store, 1)
    w1 = queue(r, "w1", clock)
    w2 = queue(r, "w2", clock, reclaim_interval=10.0)
    d, _, _ = take_started(w1)
    assert w2.take(block_ms=0) is None  # first take scans (nothing lapsed) and schedules the next
    w1.age_entry(d, 5000)
    assert w2.take(block_ms=0) is None  # reclaim not due yet on w2's clock
    clock.t += 10.0
    assert w2.take(block_ms=0).task_id == d.task_id


def lapsed_and_reclaimed(r, store, clock, n_tasks: int):
    """A job of n_tasks whose first task's lease lapsed at consumer "slow" and was taken over (and
    started) by "fast". Returns (job id, (slow queue, its delivery), (fast queue, its delivery))."""
    job = make_job(store, n_tasks)
    slow, fast = queue(r, "slow", clock), queue(r, "fast", clock)
    d, _, _ = take_started(slow)
    slow.age_entry(d, 5000)
    d2 = fast.reclaim()
    fast.start(d2)
    return job, (slow, d), (fast, d2)


@pytest.mark.parametrize("first", ["slow", "fast"])
def test_slow_worker_committing_late(r, store, clock, first):
    """A lapsed lease's first owner commits late: counted if first, ignored if second."""
    job, a, b = lapsed_and_reclaimed(r, store, clock, 2)
    if first == "fast":
        a, b = b, a
    assert a[0].commit(a[1], "pilot", result(0, rays=3), 3) == "committed"
    assert b[0].commit(b[1], "pilot", result(0, rays=3), 3) == "duplicate"
    j = store.get(job)
    assert (j.get("pilot_done"), j.get("pilot_rays")) == (1, 3)
    assert r.hlen(keys.job_results(job)) == 1


def test_failures_on_three_workers_dead_letter_the_task(r, store, clock):
    job = make_job(store, 2)
    outcomes = []
    for name in ("w1", "w2", "w3"):
        q = queue(r, name, clock)
        d, _, _ = take_started(q)
        assert d.task_id == "p0"
        outcomes.append(q.fail(d, f"boom on {name}"))
        if name == "w1":  # p0 was re-queued behind p1: take p1 out of the way (left pending)
            assert q.take(block_ms=0).task_id == "p1"
    assert outcomes == ["retry", "retry", "dead"]
    j = store.get(job)
    assert j.state == "failed" and "boom on w3" in j.get("error") and "3 worker(s)" in j.get("error")
    dead = r.xrange(keys.DEAD_LETTER)
    assert len(dead) == 1 and dead[0][1][b"task"] == b"p0" and dead[0][1][b"workers"] == b"3"
    assert r.ttl(keys.job(job)) > 0  # a failed job's keys expire after the retention


def test_worker_dead_letters_on_sixth_delivery(r, store, clock):
    """A task whose workers keep dying (no error recorded) is dead-lettered when delivered the
    sixth time, with a message that says so; other jobs are unaffected."""
    job = make_job(store, 1)
    healthy = make_job(store, 1, priority=1)
    w = Worker(r, consumer="survivor", clock=clock, lease_ms=1000)
    q = w.queue
    d = q.take(block_ms=0)
    assert d.job_id == job
    for tries in range(1, keys.MAX_DELIVERIES + 1):
        assert q.start(d)[1] == tries  # delivered, then its worker "dies": no commit, no renew
        q.age_entry(d, 5000)
        d = q.reclaim()
        assert d is not None
    assert w.process(d) == "dead"
    j = store.get(job)
    assert j.state == "failed" and "delivered 6 times" in j.get("error")
    assert q.take(block_ms=0).job_id == healthy


def test_hand_back_requeues_at_once_without_counting(r, store, clock):
    make_job(store, 1)
    w1, w2 = queue(r, "w1", clock), queue(r, "w2", clock)
    d, _, tries = take_started(w1)
    assert w1.hand_back(d)
    assert not w1.hand_back(d)  # no longer ours
    d2, _, tries2 = take_started(w2)  # no lease wait
    assert d2.task_id == d.task_id and tries2 == tries == 1


def test_cancel_releases_tasks_and_refuses_twice(r, store, clock):
    job = make_job(store, 2)
    other = make_job(store, 1)
    q = queue(r, "w1", clock)
    d = q.take(block_ms=0)  # taken just before the cancel: pending
    assert store.cancel(job) == (True, "queued")
    assert store.cancel(job) == (False, "cancelled")
    assert store.cancel("nope") == (False, None)
    assert q.pending(d.stream) == []  # the pending task released...
    assert q.take(block_ms=0).job_id == other  # ...and the queued one: only the other job's is left
    assert q.start(d) == ("cancelled", 0)  # the worker that held it drops it
    q.drop(d)
    assert 0 < r.ttl(keys.job(job)) <= 60
    assert store.list("cancelled", 0, 10)[1] == 1 and [j.id for j in store.list("queued", 0, 10)[0]] == [other]


def test_commit_after_cancel_is_ignored(r, store, clock):
    job = make_job(store, 1)
    q = queue(r, "w1", clock)
    d, _, _ = take_started(q)
    store.cancel(job)
    assert q.commit(d, "pilot", result(0), 1) == "ignored"
    assert r.hlen(keys.job_results(job)) == 0


def test_retry_requeues_only_missing_tasks(r, store, clock):
    job = make_job(store, 3)
    q = queue(r, "w1", clock)
    d0, _, _ = take_started(q)
    q.commit(d0, "pilot", result(0), 1)
    d1, _, _ = take_started(q)
    assert q.fail(d1, "fatal", dead=True) == "dead"
    assert store.retry(job) == (True, "failed")
    assert store.retry(job) == (False, "pilot")
    j = store.get(job)
    assert j.state == "pilot" and j.get("error") is None and r.ttl(keys.job(job)) == -1
    ids = sorted(q.take(block_ms=0).task_id for _ in range(2))
    assert ids == ["p1", "p2"]  # each once: p2's original entry went with the failure
    assert q.take(block_ms=0) is None


def two_scheduling_deliveries(r, store, clock):
    """A one-task pilot committed, and its scheduling task delivered twice (the first's lease
    lapsed and another worker reclaimed it): (job, its queue, delivery 1, delivery 2)."""
    job = make_job(store, 1)
    q = queue(r, "w1", clock)
    d, _, _ = take_started(q)
    q.commit(d, "pilot", result(0), 1)
    s1 = q.take(block_ms=0)
    q.age_entry(s1, 5000)
    return job, q, s1, queue(r, "w2", clock).reclaim()


def test_queue_final_runs_once(r, store, clock):
    job, q, s1, s2 = two_scheduling_deliveries(r, store, clock)
    assert q.queue_final(s1, 5, ["f0", "f1"], 99)
    assert not q.queue_final(s2, 5, ["f0", "f1"], 99)
    j = store.get(job)
    assert (j.state, j.get("final_total"), j.get("final_predicted_rays")) == ("final", 2, 99)
    assert [q.take(block_ms=0).task_id for _ in range(2)] == ["f0", "f1"]
    assert q.take(block_ms=0) is None


def test_queue_final_puts_its_staged_plan_and_specs_in_place_and_a_refused_one_none(r, store, clock):
    """The plan and the final specs are written staged (service.keys.job_staged), then put in
    place by the guarded script; a refused second delivery's staged hashes are deleted, and the
    first's plan, the pilot's specs and the final specs keep their bytes."""
    job, q, s1, s2 = two_scheduling_deliveries(r, store, clock)
    pilot_specs = r.hgetall(keys.job_tasks(job))
    plan = {"samples": b"\x01" * 1000, "predicted_error": b"0.01"}
    specs = {"f0": b"spec0", "f1": b"spec1"}
    assert q.queue_final(s1, 5, ["f0", "f1"], 99, plan=plan, specs=specs)
    assert r.hgetall(keys.job_plan(job)) == {k.encode(): v for k, v in plan.items()}
    assert r.ttl(keys.job_plan(job)) == -1  # the job's keys expire when it ends, not before
    assert r.hgetall(keys.job_tasks(job)) == {**pilot_specs, b"f0": b"spec0", b"f1": b"spec1"}
    assert not q.queue_final(s2, 5, ["f0", "f1"], 99, plan={"samples": b"other"}, specs={"f0": b"other"})
    assert r.hgetall(keys.job_plan(job)) == {k.encode(): v for k, v in plan.items()}
    assert r.hgetall(keys.job_tasks(job)) == {**pilot_specs, b"f0": b"spec0", b"f1": b"spec1"}
    assert not r.keys(keys.job_staged(job, "*", "*"))


def test_final_commits_finish_the_job(r, store, clock):
    job = make_job(store, 1)
    q = queue(r, "w1", clock)
    d, _, _ = take_started(q)
    q.commit(d, "pilot", result(0), 1)
    q.queue_final(q.take(block_ms=0), 5, ["f0"], 1)
    f0, state, _ = take_started(q)
    assert state == "final"
    assert q.commit(f0, "final", result(0), 2) == "done"
    j = store.get(job)
    assert j.state == "done" and j.get("final_rays") == 2 and j.get("finished") == clock.t
    assert store.list("done", 0, 10)[0][0].id == job


def test_a_verified_job_runs_its_verification_once_then_its_top_up(r, store, clock):
    """The last final commit of a job planned with verify queues the verification task (state
    stays final); its commit runs once (a reclaimed second delivery is a no-op), adds the top-up
    tasks to the final stage, and their last commit finishes the job. A failed verification
    task is retried as one, the job back in final."""
    job = make_job(store, 1)
    q = queue(r, "w1", clock)
    d, _, _ = take_started(q)
    q.commit(d, "pilot", result(0), 1)
    q.queue_final(q.take(block_ms=0), 5, ["f0"], 10, verify=True)
    f0, _, _ = take_started(q)
    assert q.commit(f0, "final", result(0), 2) == "verifying"
    j = store.get(job)
    assert (j.state, j.get("stage")) == ("final", keys.VERIFYING)
    v1, state, _ = take_started(q)
    assert (v1.task_id, v1.kind, v1.stream, state) == (keys.VERIFY_TASK_ID, keys.KIND_VERIFY,
                                                         keys.CONTROL_STREAM, "final")
    q.age_entry(v1, 5000)
    v2 = queue(r, "w2", clock).reclaim()
    assert q.queue_topup(v1, 5, ["f1", "f2"], 7, '{"factor": 1.5}')
    assert not q.queue_topup(v2, 5, ["f1", "f2"], 7, '{"factor": 1.5}')
    j = store.get(job)
    assert (j.state, j.get("stage"), j.get("final_total"), j.get("final_predicted_rays")) == ("final", "final", 3, 17)
    assert j.get("verdict") == '{"factor": 1.5}'
    f1, _, _ = take_started(q)
    f2, _, _ = take_started(q)
    assert q.commit(f1, "final", result(0), 2) == "committed"
    assert q.commit(f2, "final", result(0), 2) == "done"  # verified already: no second round
    assert store.get(job).state == "done"

    # a verification task that fails for good is retried as a verification task
    job = make_job(store, 1)
    d, _, _ = take_started(q)
    q.commit(d, "pilot", result(0), 1)
    q.queue_final(q.take(block_ms=0), 5, ["f0"], 10, verify=True)
    f0, _, _ = take_started(q)
    q.commit(f0, "final", result(0), 2)
    v, _, _ = take_started(q)
    assert q.fail(v, "boom", dead=True) == "dead"
    assert store.retry(job) == (True, "failed")
    assert store.get(job).state == "final"
    again, state, _ = take_started(q)
    assert (again.task_id, state) == (keys.VERIFY_TASK_ID, "final")
    assert q.queue_topup(again, 5, [], 0, "{}") and store.get(job).state == "done"


def test_failure_by_a_worker_whose_task_was_reclaimed_is_only_recorded(r, store, clock):
    """The first owner of a reclaimed task fails it late: its error is recorded, but the task is
    not re-queued (the new owner is rendering it) and no delivery is spent on a second copy."""
    job, (old, d), (new, d2) = lapsed_and_reclaimed(r, store, clock, 1)
    assert old.fail(d, "boom on old") == "lost"
    assert r.xlen(d.stream) == 1 and [p["consumer"] for p in new.pending(d.stream)] == [b"fast"]
    assert b"boom on old" in r.hget(keys.job_failures(job), "p0")
    assert new.commit(d2, "pilot", result(0), 1) == "scheduling"


def test_a_pilot_round_is_queued_once_and_schedules_again_under_a_fresh_id(r, store, clock):
    """The adaptive pilot (renderer.pilot_rounds.more_pilot): a scheduling task that finds the pilot too
    small queues one more pilot round (QUEUE_PILOT) exactly once (a reclaimed second delivery is
    a no-op), the job goes back to pilot with the round's tasks counted in pilot_total, and the
    round's last commit queues the scheduling task again as s1, whose deliveries count from 0.
    A plan made from part of the pilot (the stale first delivery) is refused; a failed
    scheduling stage of the second round is retried under its own id."""
    job = make_job(store, 1)
    q = queue(r, "w1", clock)
    d, _, _ = take_started(q)
    assert q.commit(d, "pilot", result(0), 1) == "scheduling"
    s1, state, tries = take_started(q)
    assert (s1.task_id, state, tries) == (keys.SCHEDULE_TASK_ID, "scheduling", 1)
    q.age_entry(s1, 5000)
    s2 = queue(r, "w2", clock).reclaim()  # a second delivery of the same scheduling task
    queue(r, "w2", clock).start(s2)
    assert q.queue_pilot(s1, 5, ["p1"], 1)
    assert not q.queue_pilot(s2, 5, ["p1"], 1)
    j = store.get(job)
    assert (j.state, j.get("stage"), j.get("pilot_total"), j.get("pilot_rounds")) == ("pilot", "pilot", 2, 2)
    p1, state, _ = take_started(q)
    assert (p1.task_id, p1.kind, state) == ("p1", keys.KIND_PILOT, "pilot")
    assert q.take(block_ms=0) is None  # one round queued, once
    assert q.commit(p1, "pilot", result(0), 1) == "scheduling"
    s3, state, tries = take_started(q)
    assert (s3.task_id, state, tries) == ("s1", "scheduling", 1) == (keys.schedule_task_id(2), state, tries)
    assert int(r.hget(keys.job_tries(job), "s")) == 2  # the first round's deliveries stay its own
    assert not q.queue_final(s2, 5, ["f0"], 10, pilot_results=1)  # planned from part of the pilot
    assert not q.queue_pilot(s2, 5, ["p2"], 1)
    assert store.get(job).state == "scheduling"

    # the second round's scheduling stage fails for good: retried as s1, and then plans once
    assert q.fail(s3, "boom", dead=True) == "dead"
    assert store.retry(job) == (True, "failed")
    again, state, _ = take_started(q)
    assert (again.task_id, state) == ("s1", "scheduling")
    assert q.queue_final(again, 5, ["f0"], 10, pilot_results=2)
    j = store.get(job)
    assert (j.state, j.get("final_total"), j.get("pilot_total")) == ("final", 1, 2)


def test_entries_a_multi_stream_read_hands_back_keep_their_tries(r, store, clock):
    """Tasks landing in two streams between TAKE and the blocking read make XREADGROUP answer with
    both: the lower one is handed back unstarted, so it must not give back a try it never took
    (that would take one from an earlier delivery and let a poison task run once too often)."""
    low = make_job(store, 1, priority=1)
    high = make_job(store, 1, priority=8)
    q = queue(r, "w1", clock)
    r.hset(keys.job_tries(low), "p0", 3)  # three earlier deliveries of the low job's task
    got = r.xreadgroup(keys.GROUP, "w1", {s: ">" for s in keys.STREAMS}, count=1)
    assert len(got) == 2  # both streams answered
    d = q._highest(got)
    assert d.job_id == high
    assert int(r.hget(keys.job_tries(low), "p0")) == 3
    back = q.take(block_ms=0)  # the low job's task is queued again
    assert back.job_id == low and q.start(back) == ("pilot", 4)


def test_a_cancel_or_retry_run_again_for_the_same_request_answers_as_the_first(r, store, clock):
    """redis-py sends a script again when its reply was lost (service/redis_conn.py): by the
    request's token that second run reports the first one's success instead of refusing (the API
    answered 409 to a cancel that had worked); another request is still refused."""
    job = make_job(store, 2)
    assert store.cancel(job, token="req-1") == (True, "queued")
    assert store.cancel(job, token="req-1") == (True, "queued")  # the same request, run again
    assert store.cancel(job, token="req-2") == (False, "cancelled")
    assert store.cancel(job) == (False, "cancelled")

    failed = make_job(store, 1)
    q = queue(r, "w1", clock)
    d, _, _ = take_started(q)
    assert q.fail(d, "fatal", dead=True) == "dead"
    assert store.retry(failed, token="req-3") == (True, "failed")
    queued = q.take(block_ms=0)
    assert store.retry(failed, token="req-3") == (True, "failed")  # answered, nothing re-queued again
    assert q.take(block_ms=0) is None and queued.task_id == "p0"
    assert store.retry(failed, token="req-4") == (False, "pilot")


def drop_reply_once(monkeypatch, is_it) -> list:
    """Make the first reply for which is_it(reply) holds get lost: read from the socket (the
    server has run the command), then the connection drops, as in a Redis blip. Returns the list
    the lost reply is put in."""
    import redis.connection

    real = redis.connection.AbstractConnection.read_response
    lost = []

    def read_response(self, *args, **kwargs):
        reply = real(self, *args, **kwargs)
        if not lost and is_it(reply):
            lost.append(reply)
            self.disconnect()
            raise redis.ConnectionError("connection lost before the reply was read")
        return reply

    monkeypatch.setattr(redis.connection.AbstractConnection, "read_response", read_response)
    return lost


def test_a_cancel_whose_reply_is_lost_is_not_refused_when_redis_py_sends_it_again(r, store, monkeypatch):
    """The real path: the script runs on the server, the connection drops before its reply is read,
    redis-py reconnects and sends it again (the client of service.redis_conn.connect)."""
    job = make_job(store, 2)
    lost = drop_reply_once(monkeypatch, lambda reply: isinstance(reply, list) and reply[:1] == [1])  # {1, old}
    assert store.cancel(job) == (True, "queued")
    assert lost and store.get(job).state == "cancelled"


def test_a_retry_whose_reply_is_lost_is_not_refused_when_redis_py_sends_it_again(r, store, clock, monkeypatch):
    job = make_job(store, 1)
    q = queue(r, "w1", clock)
    d, _, _ = take_started(q)
    assert q.fail(d, "fatal", dead=True) == "dead"
    lost = drop_reply_once(monkeypatch, lambda reply: reply == [1, b"failed"])  # RETRY's {1, old state}
    assert store.retry(job) == (True, "failed")
    monkeypatch.undo()
    assert lost and store.get(job).state == "pilot"
    assert q.take(block_ms=0).task_id == "p0" and q.take(block_ms=0) is None  # queued once


def test_the_groups_are_ensured_on_a_redis_at_its_maxmemory(r):
    """At maxmemory Redis refuses XGROUP CREATE ... MKSTREAM even where the group exists: an API
    restarted on a full farm died at its start (a fault sweep, session 26). Existing groups are
    enough; a missing one is still an error, which the API's start logs and serves past."""
    import redis

    q = Queue(r, "w")
    q.ensure_groups()
    r.config_set("maxmemory-policy", "noeviction")
    r.config_set("maxmemory", 1)  # below used_memory: every write is refused
    try:
        q.ensure_groups()
        r.delete(keys.STREAMS[0])  # deleting is allowed at maxmemory
        with pytest.raises(redis.OutOfMemoryError):
            q.ensure_groups()
    finally:
        r.config_set("maxmemory", 0)


def test_a_lease_renewal_without_its_group_is_a_warning_not_a_traceback(r, store, clock, caplog):
    """A Redis restarted without its AOF has lost the consumer groups and the task's entry: the
    heartbeat thread's renewal gets NOGROUP, says so in one warning and goes on beating (a fault
    sweep saw a traceback at error level, session 26)."""
    import logging
    import threading
    import time

    make_job(store, 1)
    w = Worker(r, consumer="w", clock=clock, lease_ms=300)
    d = w.queue.take(block_ms=0)
    w.queue.start(d)
    w.current = d
    for s in keys.STREAMS:
        r.delete(s)  # the groups go with their streams
    beat = threading.Thread(target=w._beat_loop)
    with caplog.at_level(logging.WARNING, logger="tolfarm.worker"):
        beat.start()
        time.sleep(0.5)
        w.stop.set()
        beat.join(5)
    assert "no longer has the consumer group" in caplog.text
    assert "heartbeat failed" not in caplog.text and "Traceback" not in caplog.text


def job_entries(r, job_id: str) -> list[str]:
    """The task ids of a job's entries in any stream (queued or pending)."""
    return sorted(f[b"task"].decode() for s in keys.STREAMS for _, f in r.xrange(s)
                  if f.get(b"job") == job_id.encode())


def test_a_failed_jobs_entries_are_released_and_its_retry_queues_each_task_once(r, store, clock):
    """A job that fails takes its queued and pending entries out of the streams, as a cancel does:
    they stayed, and the retry queued the tasks still there again (rendered twice, a QA sweep)."""
    job = make_job(store, n_tasks=4)
    a, b = queue(r, "a", clock), queue(r, "b", clock)
    d0, d1 = a.take(block_ms=0), b.take(block_ms=0)
    a.start(d0)
    b.start(d1)  # b still renders p1 when p0 fails the job
    assert job_entries(r, job) == ["p0", "p1", "p2", "p3"]
    assert a.fail(d0, "boom", dead=True) == "dead"
    assert job_entries(r, job) == []
    assert b.renew(d1) == -1  # b's lease is gone: it stops at its next checkpoint
    assert store.retry(job)[0]
    assert job_entries(r, job) == ["p0", "p1", "p2", "p3"]  # each once
    assert store.get(job).get("in_queue") == 4


def test_a_release_stops_where_the_job_left_its_state(r, store, clock):
    """A retry may queue the job's tasks anew while a release of its failure scans the streams:
    RELEASE deletes a batch only while the job is still failed, so the retry's entries stay."""
    job = make_job(store, n_tasks=3)
    q = queue(r, "a", clock)
    d = q.take(block_ms=0)
    q.start(d)
    r.hset(keys.job(job), "state", keys.FAILED)  # as if failed, its entries not yet released
    assert store.release(job, keys.CANCELLED) == 0  # not in that state: nothing deleted
    assert job_entries(r, job) == ["p0", "p1", "p2"]
    assert store.release(job, keys.FAILED) == 3
    assert job_entries(r, job) == []


def test_a_retry_read_before_the_job_failed_reads_it_again(r, store, clock, monkeypatch):
    """A retry works out the stage and the task ids from its read of the job; where the job fails
    between that read and the RETRY script (here its last pilot task commits and the scheduling
    task is dead-lettered meanwhile), the script answers "read again" instead of re-queueing the
    pilot's missing tasks, none, which left the job in its pilot with nothing queued for good."""
    job = make_job(store, 2)
    q = queue(r, "w1", clock)
    d0, d1 = q.take(block_ms=0), q.take(block_ms=0)
    q.start(d0)
    q.start(d1)
    q.commit(d0, "pilot", result(0), 1)
    real = store.r.hkeys
    fired = []

    def meanwhile(name):
        if not fired:
            fired.append(name)
            assert q.commit(d1, "pilot", result(1), 1) == "scheduling"
            s = q.take(block_ms=0)
            q.start(s)
            assert (s.kind, q.fail(s, "boom", dead=True)) == (keys.KIND_SCHEDULE, "dead")
        return real(name)

    monkeypatch.setattr(store.r, "hkeys", meanwhile)
    assert store.get(job).state == keys.PILOT
    assert store.retry(job) == (True, "failed") and fired
    j = store.get(job)
    assert (j.state, j.get("stage")) == (keys.SCHEDULING, keys.SCHEDULING)
    (again,) = [f for _, f in r.xrange(keys.CONTROL_STREAM)]
    assert again[b"task"] == keys.schedule_task_id(1).encode() and again[b"job"] == job.encode()


def test_a_retry_that_finds_the_job_failing_anew_at_every_read_says_so(r, store, clock, monkeypatch):
    """Each of the retry's reads finds the job failed again after it (another retry, a new
    failure): it raises RetryRaced having changed nothing, rather than calling the job not failed."""
    from service.jobs import RETRY_READS, RetryRaced

    job = make_job(store, 1)
    q = queue(r, "w1", clock)
    d = q.take(block_ms=0)
    q.start(d)
    assert q.fail(d, "boom", dead=True) == "dead"
    real, reads = store.get, []
    other = JobStore(r, clock=clock, retention=60)  # another API process

    def failing_anew(job_id):
        got = real(job_id)
        reads.append(got)
        assert other.retry(job_id)[0]  # another retry, then a new failure, after this read
        again = q.take(block_ms=0)
        q.start(again)
        assert q.fail(again, "boom again", dead=True) == "dead"
        return got

    monkeypatch.setattr(store, "get", failing_anew)
    with pytest.raises(RetryRaced):
        store.retry(job)
    assert len(reads) == RETRY_READS
    monkeypatch.setattr(store, "get", real)
    assert store.get(job).state == keys.FAILED and store.retry(job) == (True, "failed")


def test_a_job_failed_before_the_failure_count_existed_is_retried(r, store, clock):
    """A job failed by an earlier release has no `failed_times`: RETRY reads it as 0."""
    job = make_job(store, 1)
    q = queue(r, "w1", clock)
    d = q.take(block_ms=0)
    q.start(d)
    assert q.fail(d, "boom", dead=True) == "dead"
    r.hdel(keys.job(job), "failed_times")
    assert store.retry(job) == (True, "failed")
