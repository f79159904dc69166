"""run_tasks on several threads: results in task order, progress once per task and never two at
once, a failing task raised to the caller after the other threads stop taking tasks."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

import renderer.tasks as tasks_mod
from renderer.geometry import compile_scene
from renderer.scene import load_scene
from renderer.tasks import run_tasks, uniform_tasks
from renderer.warmup import WARM_SCENE


@pytest.fixture(scope="module")
def scene():
    doc = dict(WARM_SCENE, camera=dict(WARM_SCENE["camera"], width=16, height=16))
    return compile_scene(load_scene(doc))


def test_results_in_task_order_whatever_order_they_are_taken(scene):
    tasks = uniform_tasks(16, 16, 3, tile=4)
    order = list(range(len(tasks)))[::-1]
    many = run_tasks(scene, tasks, 4, threads=2, order=order)
    one = run_tasks(scene, tasks, 4, threads=1)
    for a, b in zip(many, one):
        assert np.array_equal(a.sums.sum_rgb, b.sums.sum_rgb) and np.array_equal(a.sums.m2, b.sums.m2)


def test_progress_once_per_task_and_never_concurrently(scene):
    tasks = uniform_tasks(16, 16, 2, tile=4)
    seen, inside = [], [0]
    overlap = []

    def progress(task, result):
        inside[0] += 1
        overlap.append(inside[0])
        time.sleep(0.002)  # long enough for another thread to finish a task meanwhile
        seen.append((id(task), int(result.sums.count.sum())))
        inside[0] -= 1

    run_tasks(scene, tasks, 1, threads=2, progress=progress)
    assert sorted(i for i, _ in seen) == sorted(id(t) for t in tasks)
    assert all(c == t.camera_samples for (i, c), t in zip(sorted(seen), sorted(tasks, key=id)))
    assert max(overlap) == 1


def test_a_failing_task_stops_the_others_and_reaches_the_caller(scene, monkeypatch):
    tasks = uniform_tasks(16, 16, 1, tile=2)  # 64 tasks
    calls = []
    real = tasks_mod.render_task
    lock = threading.Lock()

    def flaky(*args, **kwargs):
        with lock:
            calls.append(1)
            n = len(calls)
        if n == 3:
            raise RuntimeError("task 3 broke")
        return real(*args, **kwargs)

    monkeypatch.setattr(tasks_mod, "render_task", flaky)
    with pytest.raises(RuntimeError, match="task 3 broke"):
        run_tasks(scene, tasks, 0, threads=2)
    assert len(calls) < len(tasks) / 2  # the other thread stopped taking tasks
