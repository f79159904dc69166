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
from renderer.tasks import merge_rendered, merge_results, run_tasks, uniform_tasks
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


def test_the_sink_gets_every_result_once_in_task_order_however_the_tasks_are_taken(scene, monkeypatch):
    tasks = uniform_tasks(16, 16, 2, tile=2)  # 64 tasks
    real = tasks_mod.render_task

    def uneven(*args, **kwargs):  # a later task often finishes before an earlier one
        if int(args[1][0]) % 3 == 0:
            time.sleep(0.001)
        return real(*args, **kwargs)

    monkeypatch.setattr(tasks_mod, "render_task", uneven)
    got, inside, overlap = [], [0], []

    def sink(i, result):
        inside[0] += 1
        overlap.append(inside[0])
        got.append((i, int(result.sums.count.sum())))
        inside[0] -= 1

    for threads, order in ((2, None), (2, list(range(len(tasks)))[::-1]), (1, None)):
        got.clear()
        kept = run_tasks(scene, tasks, 3, threads=threads, order=order, sink=sink)
        assert [i for i, _ in got] == list(range(len(tasks)))
        assert all(c == tasks[i].camera_samples for i, c in got)
        assert kept == [None] * len(tasks)  # a sunk result is not held
    assert max(overlap) == 1


def test_merging_while_rendering_gives_the_bytes_of_merging_after(scene):
    # pixels repeated across tasks (two sample ranges each), where the merge order shows in the bytes
    first, second = uniform_tasks(16, 16, 3, tile=4), uniform_tasks(16, 16, 2, tile=8, sample_start=3)
    tasks = [t for pair in zip(first, second) for t in pair] + first[len(second):]
    after = merge_results(256, tasks, run_tasks(scene, tasks, 9, threads=1))[0]
    for threads, order in ((2, None), (2, list(range(len(tasks)))[::-1]), (1, None)):
        during = merge_rendered(scene, tasks, 9, 256, threads=threads, order=order)[0]
        for name in ("sum_rgb", "sum2_rgb", "count", "mean", "m2", "rays", "odd_sum_rgb", "odd_count"):
            assert np.array_equal(getattr(during, name), getattr(after, name)), name
    into = merge_rendered(scene, first, 9, 256, threads=2)
    assert merge_rendered(scene, second, 9, 256, threads=2, into=into) is into
    both = merge_results(256, first + second, run_tasks(scene, first + second, 9, threads=1))[0]
    assert np.array_equal(into[0].m2, both.m2) and np.array_equal(into[0].count, both.count)


def test_a_failing_sink_stops_the_render_and_reaches_the_caller(scene):
    tasks = uniform_tasks(16, 16, 1, tile=2)  # 64 tasks
    sunk = []

    def sink(i, result):
        assert result is not None  # a failed turn is not taken again by the other thread
        if i == 2:
            raise RuntimeError("merge 2 broke")
        sunk.append(i)

    with pytest.raises(RuntimeError, match="merge 2 broke"):
        run_tasks(scene, tasks, 0, threads=2, sink=sink)
    assert sunk == [0, 1]  # nothing after the failure, and never out of order
