"""Render tasks and their parallel execution in one process.

A `Task` is what a worker (or a thread of the local renderer) renders: pixels, per-pixel sample
ranges and rates. Threads of one process share the Embree BVH; the Embree queries and the numba
kernels release the GIL, so two threads keep two cores busy. Results merge in task order, so the image
does not depend on which thread finished first.
"""
from __future__ import annotations

import functools
import threading
from dataclasses import dataclass
from typing import Callable, Iterable

import numpy as np

from .accel import get_accel
from .accum import PilotSums, SampleSums
from .compiled import CompiledScene
from .sparse_pilot import compact_rows
from .tracer import STREAM_FINAL, TaskResult, TraceSettings, render_task
from .workpool import default_threads, pool


@dataclass
class Task:
    """pixels (n,) int64 flat ids; sample_start, sample_count (n,) int64; rates (n, L) or None."""

    pixels: np.ndarray
    sample_start: np.ndarray
    sample_count: np.ndarray
    rates: np.ndarray | None = None
    stream: int = STREAM_FINAL
    pilot: bool = False

    @property
    def camera_samples(self) -> int:
        return int(self.sample_count.sum())


def tile_pixels(width: int, height: int, tile: int) -> list[np.ndarray]:
    """Flat pixel ids of each tile x tile block, row-major over tiles; (n,) int64 each."""
    ids = np.arange(width * height, dtype=np.int64).reshape(height, width)
    # a copy per tile (ravel of a strided block; a 1-row or full-width block is copied too)
    return [ids[y0:y0 + tile, x0:x0 + tile].flatten()
            for y0 in range(0, height, tile) for x0 in range(0, width, tile)]


@functools.lru_cache(maxsize=4)
def tile_order(width: int, height: int, tile: int) -> np.ndarray:
    """(width * height,) int64, read-only: every pixel id in tile order, tile_pixels' tiles one
    after the other. Made once per image and tile size (the cuts of a job's final stage and its
    top-up each made it anew: ~8 ms at 1024^2)."""
    out = np.concatenate(tile_pixels(width, height, tile))
    out.flags.writeable = False
    return out


def uniform_tasks(width: int, height: int, spp: int, tile: int = 32, sample_start: int = 0) -> list[Task]:
    """Tiles with spp camera samples per pixel, uniform path tracing (no rate levels)."""
    tasks = []
    for px in tile_pixels(width, height, tile):
        n = px.shape[0]
        tasks.append(Task(px, np.full(n, sample_start, np.int64), np.full(n, spp, np.int64)))
    return tasks


def longest_first(tasks: list, cost_sample: np.ndarray) -> list[int]:
    """Indices of `tasks` by predicted rays, sum over its pixels of sample_count * C_p (cost_sample
    (P,) rays per camera sample, at least 1), largest first, ties in task order.

    The order tasks are handed out in, never the order their results merge in: with the big tasks
    first, the last ones a worker takes are the small remainders, so the workers run out of work
    at nearly the same time (the final stage's tail is short). Takes renderer Tasks and
    service.scheduling.TaskSpecs alike (both have pixels and sample_count)."""
    c = np.maximum(np.asarray(cost_sample, np.float64), 1.0)
    rays = [float(np.sum(t.sample_count * c[t.pixels])) for t in tasks]
    return sorted(range(len(tasks)), key=lambda i: (-rays[i], i))


def run_tasks(scene: CompiledScene, tasks: list[Task], seed: int, settings: TraceSettings = TraceSettings(),
              threads: int | None = None, progress: Callable[[Task, TaskResult], None] | None = None,
              order: list[int] | None = None,
              sink: Callable[[int, TaskResult], None] | None = None) -> list[TaskResult | None]:
    """Render tasks on `threads` threads; results in task order. progress(task, result) per task,
    as each finishes (on one thread: in task order), never two calls at once.
    order: the indices in the order the threads take them (default: task order).
    sink(i, result): each result in task order, as soon as every result before it has been sunk,
    on the rendering thread that has it then (never two calls at once); a sunk result is not kept
    (its entry of the returned list is None). merge_results's work thus runs while the other
    threads render, not after the last task (merge_rendered)."""
    accel = get_accel(scene)  # build once, before the threads share it
    threads = threads or default_threads()

    def one(t: Task) -> TaskResult:
        return render_task(scene, t.pixels, t.sample_start, t.sample_count, t.rates, seed, t.stream,
                           settings, t.pilot, accel)

    results: list[TaskResult | None] = [None] * len(tasks)
    if threads == 1 or len(tasks) <= 1:
        for i, t in enumerate(tasks):
            results[i] = one(t)
            if progress:
                progress(t, results[i])
            if sink:
                sink(i, results[i])
                results[i] = None
        return results
    # Each thread takes the next task itself, and nothing waits per task: a caller woken for
    # every result took the GIL from the rendering threads once a task (tile 16^2 at 1 spp on
    # the low mountain, 128^2: 17 against 24 ms, and 11 against 18).
    queue = iter(order or range(len(tasks)))
    lock = threading.Lock()
    sinking = threading.Lock()  # one sink call at a time, in task order
    sunk = [0]  # results 0 .. sunk[0] - 1 have been sunk (read and written under `sinking`)
    failed: list[BaseException] = []

    def drain() -> None:
        # whoever stored a result takes its turn here after storing it, so none is left behind;
        # the next one to sink is None until it is rendered (it is set to None again once sunk)
        with sinking:
            while sunk[0] < len(tasks):
                with lock:
                    i = sunk[0]
                    if failed or results[i] is None:
                        return
                    r, results[i] = results[i], None
                try:
                    sink(i, r)
                except BaseException as exc:  # recorded before another thread may take a turn
                    with lock:
                        failed.append(exc)
                    return
                sunk[0] = i + 1

    def worker() -> None:
        while True:
            with lock:
                i = None if failed else next(queue, None)
            if i is None:
                return
            try:
                r = one(tasks[i])
                with lock:
                    results[i] = r
                    if progress:
                        progress(tasks[i], r)
                if sink:
                    drain()
            except BaseException as exc:  # the others stop taking tasks; the caller gets it
                with lock:
                    failed.append(exc)
                return

    # the calling thread is one of the workers: it is awake, where a pool thread that slept
    # through the scheduling stage took ~0.2 ms to start its first task (on this VM), and it
    # needs no waking when the last task is done. Jobs at 128^2, relMSE 1e-3 (medians of 31 / 21,
    # alternating processes): low mountain 22.6 -> 22.1 ms, high mountain 35.5 -> 35.0 ms
    others = [pool(threads, "render").submit(worker) for _ in range(min(threads, len(tasks)) - 1)]
    worker()
    for f in others:
        f.result()
    if failed:
        raise failed[0]
    return results


def merge_results(n_pixels: int, tasks: Iterable[Task], results: Iterable[TaskResult],
                  levels: int | None = None, into: tuple[SampleSums, PilotSums | None] | None = None
                  ) -> tuple[SampleSums, PilotSums | None]:
    """Merge task results into image-wide accumulators (n_pixels,), in the order given.

    into: accumulators of earlier tasks to go on merging into (updated in place and returned),
    the same bytes as merging all the tasks from zeros in one call; otherwise new ones, with a
    PilotSums of `levels` levels if levels is given."""
    acc = _accumulators(n_pixels, levels, into)
    for t, r in zip(tasks, results):
        _merge_one(acc, t, r)
    return acc


def merge_rendered(scene: CompiledScene, tasks: list[Task], seed: int, n_pixels: int,
                   settings: TraceSettings = TraceSettings(), threads: int | None = None,
                   progress: Callable[[Task, TaskResult], None] | None = None, order: list[int] | None = None,
                   levels: int | None = None, into: tuple[SampleSums, PilotSums | None] | None = None,
                   rows: np.ndarray | None = None) -> tuple[SampleSums, PilotSums | None]:
    """merge_results(n_pixels, tasks, run_tasks(...), levels, into), the same bytes, with each
    result merged on a rendering thread as soon as those before it in task order are (run_tasks'
    sink) and then dropped: the merge overlaps the other threads' rendering instead of following
    the last task with every core but one idle, and the results are never all held at once. With
    `order` (the hand-out order) other than task order, a merge waits for the tasks before it.
    rows: the pixels (ascending flat ids) the accumulators' rows hold, if not all n_pixels of the
    image in order: compact sums of the few pixels some round samples
    (renderer.sparse_pilot.compact_rows; every task's pixels among them)."""
    acc = _accumulators(n_pixels if rows is None else rows.size, levels, into)

    def sink(i: int, r: TaskResult) -> None:
        _merge_one(acc, tasks[i], r, None if rows is None else compact_rows(rows, tasks[i].pixels))

    run_tasks(scene, tasks, seed, settings, threads, progress, order, sink=sink)
    return acc


def _accumulators(n_pixels: int, levels: int | None, into: tuple[SampleSums, PilotSums | None] | None
                  ) -> tuple[SampleSums, PilotSums | None]:
    if into is not None:
        return into
    return SampleSums.zeros(n_pixels), PilotSums.zeros(n_pixels, levels) if levels is not None else None


def _merge_one(acc: tuple[SampleSums, PilotSums | None], t: Task, r: TaskResult,
               at: np.ndarray | None = None) -> None:
    """Task t's result into the accumulators' rows `at` (default its pixels: image order)."""
    sums, psums = acc
    at = t.pixels if at is None else at
    sums.merge_into(at, r.sums)
    if psums is not None and r.pilot is not None:
        psums.merge_into(at, r.pilot)
