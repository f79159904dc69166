"""Two worker processes racing to run the same job's scheduling stage (a delivery and its reclaim
after a lapsed lease, released at the same instant): both plan, exactly one queues the final tasks."""
from __future__ import annotations

import dataclasses
import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import PYTHON, child_env, reference_image, wait_for

from renderer.scene import load_scene
from service import keys
from service.assembly import image, merge_results
from service.jobs import JobStore
from service.jobspec import JobSpec
from service.scheduling import pilot_tasks
from worker.loop import Worker
from worker.queue import Queue

CONTENDER = Path(__file__).with_name("race_schedule.py")


@pytest.mark.timeout(240)
def test_two_processes_racing_to_schedule_exactly_one_does(r, redis_url, scene_doc):
    store = JobStore(r)
    store.queue.ensure_groups()
    scene = load_scene(scene_doc)
    sid = store.put_scene(scene)
    spec = JobSpec(scene_id=sid, spp=4, pilot={"spp": 2}, tile_size=16, seed=3)
    job = store.create(spec, sid, 32, 32, pilot_tasks(spec, 32, 32))
    assert Worker(r, block_ms=50).run(max_tasks=4) == 4  # the pilot, rendered in this process
    assert store.get(job).state == keys.SCHEDULING

    a, b = Queue(r, "racer-a"), Queue(r, "racer-b")
    da = a.take(block_ms=0)
    assert (da.kind, da.task_id) == (keys.KIND_SCHEDULE, keys.SCHEDULE_TASK_ID)
    a.age_entry(da, 60_000)  # racer-a's lease lapsed: racer-b takes the task over...
    db = b.reclaim()
    assert db.entry_id == da.entry_id  # ...while racer-a still holds its delivery
    start = "tf:test:race"
    procs = [subprocess.Popen([PYTHON, str(CONTENDER), redis_url, name, json.dumps(dataclasses.asdict(d)),
                               start], env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for name, d in (("racer-a", da), ("racer-b", db))]
    try:
        wait_for(lambda: r.llen(f"{start}:ready") == 2 or any(p.poll() is not None for p in procs),
                 120, 0.05, "both contenders at the start line")
        r.lpush(start, "go", "go")
        outs = [p.communicate(timeout=120) for p in procs]
    finally:
        for p in procs:
            p.kill()
            p.wait(10)
    outcomes = sorted(o.strip().splitlines()[-1] if o.strip() else f"no output: {e[-2000:]}"
                      for o, e in outs)
    assert outcomes == ["duplicate", "scheduled"]

    j = store.get(job)
    n = j.get("final_total")
    assert j.state == keys.FINAL and n >= 1
    queued = [f[b"task"].decode() for _, f in r.xrange(keys.stream(spec.priority))]
    assert sorted(queued) == sorted(f"f{i}" for i in range(n))  # published once, not twice
    assert r.xlen(keys.CONTROL_STREAM) == 0 and r.xpending(keys.CONTROL_STREAM, keys.GROUP)["pending"] == 0
    # The winner's plan renders the job to the same image as a direct render.
    assert Worker(r, block_ms=50).run(idle_exit=0.5) == n
    assert store.get(job).state == keys.DONE
    merged = merge_results(store.results(job), 32 * 32)
    assert np.array_equal(image(merged.sums, 32, 32), reference_image(scene_doc, 4, 2, 3))
