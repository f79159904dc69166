"""JobStore (service/jobs.py) against a real Redis: what a submission leaves behind."""
from __future__ import annotations

import time

import numpy as np
import pytest

from service import keys
from service.jobs import JobStore
from service.jobspec import JobSpec
from service.scheduling import TaskSpec

SCENE_ID = "0" * 64


def tasks(n: int) -> list[TaskSpec]:
    return [TaskSpec(np.array([i], np.int64), np.zeros(1, np.int64), np.ones(1, np.int64)) for i in range(n)]


def test_a_submission_killed_before_its_job_is_created_leaks_no_specs_for_ever(r, monkeypatch):
    """The pilot specs are written before CREATE_JOB: an API that dies between the two leaves a
    spec hash that expires (keys.SUBMIT_TTL); a created job's specs live as long as the job."""
    store = JobStore(r)
    store.queue.ensure_groups()
    spec = JobSpec(scene_id=SCENE_ID, spp=2, pilot={"spp": 1})

    def killed(*_a, **_k):
        raise SystemExit("the API process dies here")

    monkeypatch.setattr(store.queue, "job_script", killed)
    with pytest.raises(SystemExit):
        store.create(spec, SCENE_ID, 3, 1, tasks(3))
    [leaked] = r.keys(keys.job_tasks("*"))
    assert r.hlen(leaked) == 3 and 0 < r.ttl(leaked) <= keys.SUBMIT_TTL
    monkeypatch.undo()

    job = store.create(spec, SCENE_ID, 3, 1, tasks(3))
    assert r.hlen(keys.job_tasks(job)) == 3 and r.ttl(keys.job_tasks(job)) == -1
    assert r.ttl(keys.job(job)) == -1


def test_cancel_frees_the_heavy_keys_at_once_and_keeps_the_record(r):
    """A cancelled job never runs again: its specs, results and plan go at once (what the 507
    means by "jobs are cancelled"); its job hash stays, with the retention's TTL."""
    from worker.queue import Queue
    from service.assembly import pack_result
    from renderer.accum import SampleSums

    store = JobStore(r)
    store.queue.ensure_groups()
    job = store.create(JobSpec(scene_id=SCENE_ID, spp=2, pilot={"spp": 1}), SCENE_ID, 3, 1, tasks(3))
    q = Queue(r, "w")
    d = q.take(block_ms=0)
    q.start(d)
    assert q.commit(d, "pilot", pack_result(np.array([0]), SampleSums.zeros(1), None), 1) == "committed"
    r.hset(keys.job_plan(job), "samples", b"x")
    assert store.cancel(job) == (True, "pilot")
    for k in (keys.job_tasks(job), keys.job_results(job), keys.job_plan(job), keys.job_image(job)):
        assert not r.exists(k), k
    assert store.get(job).state == "cancelled" and 0 < r.ttl(keys.job(job)) <= keys.RETENTION
    assert store.get(job).get("pilot_done") == 1


def test_results_of_one_stage_are_read_alone(r):
    """JobStore.results(job, "f") returns the final and top-up results and nothing of the
    pilot's (a tolerance job's image reads only those); without a stage, every result."""
    store = JobStore(r)
    key = keys.job_results("j1")
    r.hset(key, mapping={"p0": b"a", "p1": b"b", "f0": b"c", "f12": b"d"})
    assert sorted(store.results("j1", "f")) == [("f0", b"c"), ("f12", b"d")]
    assert sorted(store.results("j1", "p")) == [("p0", b"a"), ("p1", b"b")]
    assert sorted(store.results("j1")) == [("f0", b"c"), ("f12", b"d"), ("p0", b"a"), ("p1", b"b")]
    assert store.results("nothing", "f") == []


def test_results_come_in_merge_order_a_batch_at_a_time(r, monkeypatch):
    """The values are fetched RESULTS_BATCH at a time while they are iterated (a 4096^2 job's were
    all held at once: session 26), in task order whatever the hash's order, and merge into the
    same bytes as the pairs read at once and sorted; a value deleted after the ids were read is
    skipped."""
    from renderer.accum import SampleSums
    from service import assembly
    from service.assembly import merge_results, pack_result

    rng = np.random.default_rng(3)
    values = {}
    for tid in ("f10", "p1", "f2", "p0", "f0", "f1", "p10", "f3"):
        s = SampleSums.zeros(4)
        s.count[:] = rng.integers(1, 5, 4)
        s.mean[:] = rng.random(4)
        s.m2[:] = rng.random(4)
        s.sum_rgb[:] = rng.random((4, 3))
        values[tid] = pack_result(np.arange(4), s, None)
    r.hset(keys.job_results("j"), mapping=values)
    monkeypatch.setattr(assembly, "RESULTS_BATCH", 3)
    fetched = []
    real_hmget = r.hmget
    monkeypatch.setattr(r, "hmget", lambda key, ids: fetched.append(list(ids)) or real_hmget(key, ids))
    got = JobStore(r).results("j")
    assert got.ids == ["p0", "p1", "p10", "f0", "f1", "f2", "f3", "f10"] and fetched == []
    plain = sorted(values.items(), key=lambda kv: assembly.task_key(kv[0]))
    a, b = merge_results(got, 4).sums, merge_results(plain, 4).sums
    assert [len(x) for x in fetched] == [3, 3, 2]
    for name in ("count", "mean", "m2", "sum_rgb"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    later = JobStore(r).results("j", "f", since=1)
    r.hdel(keys.job_results("j"), "f2")
    assert [tid for tid, _ in later] == ["f1", "f3", "f10"]


def test_admission_reserves_each_unfinished_jobs_memory_so_admitted_jobs_can_finish(r):
    """Each unfinished job holds its estimate (service.capacity.job_bytes) in keys.MEM_RESERVED
    from its creation to its end, and a new job is admitted only while the memory in use plus the
    reservations plus its own estimate fit: jobs admitted one after another against the memory in
    use alone filled Redis between them and none finished (a fault sweep, session 26)."""
    from service.capacity import check_room, job_bytes
    from service.errors import ApiError

    store = JobStore(r)
    store.queue.ensure_groups()
    spec = JobSpec(scene_id=SCENE_ID, spp=2, pilot={"spp": 1})
    used = int(r.info("memory")["used_memory"])
    limit = used + 64 * 2**20
    r.config_set("maxmemory-policy", "noeviction")
    r.config_set("maxmemory", limit)
    try:
        admitted = []
        for _ in range(40):
            try:
                check_room(r, 0.2, 32, 32)
            except ApiError as exc:
                assert exc.status == 507 and exc.extra["reserved"] == len(admitted) * job_bytes(32, 32)
                break
            admitted.append(store.create(spec, SCENE_ID, 32, 32, tasks(1)))
        # what the memory in use left room for, not more, though the jobs wrote almost nothing yet
        room = 0.8 * limit - int(r.info("memory")["used_memory"])
        assert 0 < len(admitted) <= room // job_bytes(32, 32) + 1 < 40
        assert int(r.get(keys.MEM_RESERVED)) == len(admitted) * job_bytes(32, 32)
        assert store.cancel(admitted[0])[0] and store.cancel(admitted[0])[0] is False  # the second: no change
        assert int(r.get(keys.MEM_RESERVED)) == (len(admitted) - 1) * job_bytes(32, 32)
        check_room(r, 0.2, 32, 32)  # its room is back
    finally:
        r.config_set("maxmemory", 0)


def test_expired_jobs_leave_the_indexes_and_the_metric(r):
    """A finished job's keys expire after the retention, and its ids in the job indexes go with
    them (keys.JOBS_EXPIRY, on the next submission, listing or scrape): they stayed for good, and
    tolfarm_jobs{state} counted every job ever finished. A job whose record is kept longer stays
    indexed; a retried one leaves the expiry set."""
    from conftest import wait_for
    from service.metrics import FarmCollector

    store = JobStore(r, retention=1)
    store.queue.ensure_groups()
    spec = JobSpec(scene_id=SCENE_ID, spp=2, pilot={"spp": 1})
    gone, kept, retried = (store.create(spec, SCENE_ID, 3, 1, tasks(3)) for _ in range(3))
    for job in (gone, kept):
        assert store.cancel(job)[0]
    q = store.queue
    d = q.take(block_ms=0)
    while d.job_id != retried:
        d = q.take(block_ms=0)
    q.start(d)
    assert q.fail(d, "boom", dead=True) == "dead"
    assert r.zcard(keys.JOBS_EXPIRY) == 3
    assert store.retry(retried)[0]
    assert r.zscore(keys.JOBS_EXPIRY, retried) is None  # unfinished again
    r.expire(keys.job(kept), 600)  # its record kept longer (by hand)
    wait_for(lambda: not r.exists(keys.job(gone)), 10, 0.05, "the cancelled job's record to expire")
    samples = {s.labels.get("state"): s.value for m in FarmCollector(r).collect()
               if m.name == "tolfarm_jobs" for s in m.samples}
    assert samples["cancelled"] == 1 and samples["pilot"] == 1  # the expired one no longer counted
    assert r.zscore(keys.JOBS, gone) is None and r.zscore(keys.jobs_in_state(keys.CANCELLED), gone) is None
    assert r.zscore(keys.JOBS, kept) is not None and r.zscore(keys.JOBS_EXPIRY, kept) > time.time() + 500
    jobs, total = store.list(None, 0, 10)
    assert total == 2 and {j.id for j in jobs} == {kept, retried}


def test_jobs_finished_before_the_expiry_index_are_indexed_at_the_start(r):
    """Jobs finished by a farm before keys.JOBS_EXPIRY existed have no place in it: the API's
    start gives the living ones theirs and takes the expired ones out of every index (pruning
    walks the expiry index alone, so they stayed for good: a QA sweep)."""
    store = JobStore(r, retention=600)
    store.queue.ensure_groups()
    spec = JobSpec(scene_id=SCENE_ID, spp=2, pilot={"spp": 1})
    old_gone, old_kept = (store.create(spec, SCENE_ID, 3, 1, tasks(3)) for _ in range(2))
    for job in (old_gone, old_kept):
        assert store.cancel(job)[0]
    r.delete(keys.JOBS_EXPIRY)  # as a farm before it left them
    r.delete(keys.job(old_gone))  # its keys expired
    assert store.index_finished(batch=1) == 1
    assert r.zscore(keys.JOBS, old_gone) is None and r.zscore(keys.jobs_in_state(keys.CANCELLED), old_gone) is None
    assert 0 < r.zscore(keys.JOBS_EXPIRY, old_kept) - time.time() <= 600
    assert store.index_finished() == 0  # once is enough
