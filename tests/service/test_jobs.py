"""JobStore (service/jobs.py) against a real Redis: what a submission leaves behind."""
from __future__ import annotations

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
