"""GET /v1/jobs/{id}'s payload through a job's whole life, as the real Lua scripts write the job hash
(real Redis, injected clock, no rendering): per stage tasks done / total and rays done / predicted,
predicted error, elapsed, the ETA from the cost model once the pilot is done, and errors."""
from __future__ import annotations

import numpy as np
import pytest

from service import keys
from service.jobs import JobStore
from service.jobspec import JobSpec
from service.routers.jobs import status
from service.scheduling import TaskSpec
from worker.queue import Queue

SCENE_ID = "0" * 64


class ManualClock:
    def __init__(self, t: float):
        self.t = t

    def now(self) -> float:
        return self.t


@pytest.fixture
def clock():
    return ManualClock(1000.0)


@pytest.fixture
def store(r, clock):
    s = JobStore(r, clock=clock, retention=60)
    s.queue.ensure_groups()
    return s


def new_job(store: JobStore, n_pilot: int) -> str:
    tasks = [TaskSpec(np.array([i], np.int64), np.zeros(1, np.int64), np.ones(1, np.int64))
             for i in range(n_pilot)]
    spec = JobSpec(scene_id=SCENE_ID, tolerance={"mode": "image_relmse", "value": 0.01})
    return store.create(spec, SCENE_ID, n_pilot, 1, tasks)


def run_task(q: Queue, clock: ManualClock, t_start: float, t_commit: float, stage: str, rays: int) -> str:
    clock.t = t_start
    d = q.take(block_ms=0)
    assert d is not None and q.start(d)[1] == 1
    clock.t = t_commit
    return q.commit(d, stage, b"result", rays)  # the status reads counters, never result bytes


def test_status_through_a_jobs_life_carries_progress_predictions_elapsed_and_eta(r, store, clock):
    job_id = new_job(store, 2)
    q = Queue(r, "w1", clock=clock, lease_ms=1000)
    view = lambda now: status(store.get(job_id), now=now)  # noqa: E731

    st = view(1000.0)
    assert (st.state, st.stage, st.elapsed, st.eta, st.error, st.predicted_error) == (
        "queued", "pilot", 0.0, None, None, None)
    assert st.progress["pilot"].model_dump() == {"tasks_done": 0, "tasks_total": 2, "rays_done": 0,
                                                 "rays_predicted": None}
    assert st.progress["final"].tasks_total is None and st.progress["final"].rays_predicted is None

    assert run_task(q, clock, 1010.0, 1012.0, "pilot", 300) == "committed"
    st = view(1015.0)
    assert st.state == "pilot" and st.started == 1010.0 and st.elapsed == 15.0
    assert st.eta is None  # no cost model before the pilot is done
    assert (st.progress["pilot"].tasks_done, st.progress["pilot"].rays_done) == (1, 300)
    assert st.progress["pilot"].rays_predicted == 600  # 300 rays per tile so far, 2 tiles

    assert run_task(q, clock, 1012.0, 1020.0, "pilot", 100) == "scheduling"
    st = view(1020.5)
    assert st.state == "scheduling" and st.eta is None
    assert (st.progress["pilot"].tasks_done, st.progress["pilot"].rays_done) == (2, 400)
    assert st.progress["pilot"].rays_predicted == 400  # every tile in: the prediction is the count

    # the scheduling stage publishes the cost model's prediction: 4000 rays in 2 final tasks
    clock.t = 1021.0
    d = q.take(block_ms=0)
    assert d.kind == keys.KIND_SCHEDULE and q.start(d)[1] == 1
    assert q.queue_final(d, keys.PRIORITY_DEFAULT, ["f0", "f1"], 4000, predicted_error=0.0093)
    st = view(1021.0)
    assert st.state == "final" and st.stage == "final" and st.predicted_error == 0.0093
    assert st.progress["final"].model_dump() == {"tasks_done": 0, "tasks_total": 2, "rays_done": 0,
                                                 "rays_predicted": 4000}
    # no final task in yet: the pilot's measured rate (400 rays in 10 s) prices the prediction
    assert st.eta == pytest.approx(4000 / 40.0)

    assert run_task(q, clock, 1021.0, 1031.0, "final", 1000) == "committed"
    st = view(1031.0)
    # 1000 rays in the 10 s since scheduling: the other 3000 predicted take 30 s more
    assert st.eta == pytest.approx(30.0) and st.progress["final"].rays_done == 1000
    assert view(1041.0).eta == pytest.approx(3000 / (1000 / 20.0))  # the rate is re-measured

    assert run_task(q, clock, 1031.0, 1045.0, "final", 2900) == "done"
    st = view(9999.0)
    assert st.state == "done" and st.finished == 1045.0 and st.elapsed == 45.0 and st.eta is None
    assert st.progress["final"].model_dump() == {"tasks_done": 2, "tasks_total": 2, "rays_done": 2900
                                                 + 1000, "rays_predicted": 4000}
    assert st.error is None and st.predicted_error == 0.0093


def test_status_of_a_failed_job_carries_the_error_and_the_stage_it_failed_in(r, store, clock):
    job_id = new_job(store, 1)
    q = Queue(r, "w1", clock=clock, lease_ms=1000)
    clock.t = 1003.0
    d = q.take(block_ms=0)
    q.start(d)
    clock.t = 1007.0
    assert q.fail(d, "ValueError: bad pixel (at tracer.py:12 shade)", dead=True) == "dead"
    st = status(store.get(job_id), now=2000.0)
    assert st.state == "failed" and st.stage == "pilot" and st.elapsed == 7.0 and st.eta is None
    assert "task p0 dead-lettered" in st.error and "ValueError: bad pixel" in st.error
