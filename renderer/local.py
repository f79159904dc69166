"""The two stages run in one process (the embedded default, `tolfarm render`): no Redis, no server.

Same functions as the farm (renderer.job), tasks rendered on threads of this process.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

from .accum import SampleSums
from .compiled import CompiledScene
from . import sparse_pilot as sparse
from .emitter_edges import edge_moments
from .job import (Assembled, JobSettings, Schedule, assemble, block_classes, check, final_tasks, schedule,
                  summary, topup_tasks, wants_classes)
from .pilot_rounds import more_pilot, pilot_tasks, sparse_first
from .tasks import Task, merge_rendered
from .tracer import TaskResult, TraceSettings
from .verify import Verdict
from .workpool import in_background

# progress(stage, task, result, tasks_in_stage): called after each task; stage "pilot" (every
# round of the adaptive pilot, renderer.pilot_rounds.more_pilot; tasks_in_stage: that round's), "final" or
# "topup" (the verification round's tasks, renderer.verify)
Progress = Callable[[str, Task, TaskResult, list[Task]], None]

# the stages a job's summary times (summary["times_s"], seconds, besides "total"), in order: the
# pilot's rounds, scheduling (the plan and the final cut), the final stage, and the verification
# round (check and top-up, or the second of two final rounds)
STAGES = ("pilot", "scheduling", "final", "verify")


@dataclass
class LocalResult:
    out: Assembled
    schedule: Schedule
    pilot: SampleSums  # image order, or the sparse round's compact sums (renderer.sparse_pilot.is_compact)
    final: SampleSums  # final and top-up samples merged
    verdict: Verdict  # the verification round's (renderer.verify)
    summary: dict


def render_to_tolerance(scene: CompiledScene, job: JobSettings, seed: int = 0,
                        trace: TraceSettings = TraceSettings(), threads: int | None = None,
                        progress: Progress | None = None,
                        on_schedule: Callable[[Schedule, list[Task]], None] | None = None) -> LocalResult:
    """Pilot (its rounds until it is big enough, renderer.pilot_rounds.more_pilot), schedule, final, the
    verification round; returns the assembled outputs and a JSON-ready summary."""
    W, H = scene.camera.width, scene.camera.height
    t0 = time.perf_counter()
    merged, round_tasks = None, pilot_tasks(W, H, job)
    # the sparse round merges into sums of its own pixels (renderer.sparse_pilot.is_compact), a
    # round completing it into image-order ones
    rows = sparse.sampled_pixels(W, H) if sparse_first(job, W, H) else None
    while round_tasks:
        if merged is not None and rows is not None:
            merged, rows = sparse.expand(*merged, rows, W * H), None
        # each round merged after the earlier ones, in task order, as the farm merges p0, p1, ...
        merged = merge_rendered(
            scene, round_tasks, seed, W * H, trace, threads,
            (lambda t, r, rt=round_tasks: progress("pilot", t, r, rt)) if progress else None,
            levels=len(job.pilot_rates), into=merged, rows=rows)
        round_tasks = more_pilot(merged[0], W, H, job, scene.emits)
    psums, pstats = merged
    t1 = time.perf_counter()
    # the block classes (geometry alone) on the otherwise idle second core while the schedule
    # pools the pilot's ratios: they are needed only after those (renderer.pilot.level_stats).
    # The low mountain at 128^2, relMSE 1e-3: the job 22.8 -> 22.4 ms (medians of 41, interleaved)
    classes = (in_background(block_classes, scene, psums, W, H, job).result
               if wants_classes(psums, W, H, job) else None)
    edges = edge_moments(scene, seed, threads)
    sched = schedule(psums, pstats, W, H, job, edges, classes)
    del merged, pstats  # the per-level sums (120 bytes a pixel at L = 2) end with the plan
    ftasks = final_tasks(sched.plan, W, H, job)
    t2 = time.perf_counter()
    if on_schedule:
        on_schedule(sched, ftasks)
    # taken in task order, which is the farm's hand-out order (renderer.job.cut_tasks: longest
    # first), and merged as they are rendered: no task's results are held through the check and
    # top-up (at 1024^2 they were ~200 MB of a ~0.9 GB peak; on a VM new memory costs ~13 us a page)
    fsums, _ = merge_rendered(scene, ftasks, seed, W * H, trace, threads,
                              (lambda t, r: progress("final", t, r, ftasks)) if progress else None)
    t3 = time.perf_counter()
    verdict = check(fsums, psums, sched.plan, sched.I, job, W, H)
    ttasks = topup_tasks(sched.plan, verdict, W, H, job)
    # the top-up merged after the final tasks, as the farm merges f0, f1, ... (its ids continue them)
    merge_rendered(scene, ttasks, seed, W * H, trace, threads,
                   (lambda t, r: progress("topup", t, r, ttasks)) if progress else None, into=(fsums, None))
    t4 = time.perf_counter()
    out = assemble(fsums, sched, job, W, H)
    times = {**dict(zip(STAGES, (t1 - t0, t2 - t1, t3 - t2, t4 - t3))), "total": time.perf_counter() - t0}
    return LocalResult(out=out, schedule=sched, pilot=psums, final=fsums, verdict=verdict,
                       summary=summary(sched, psums, fsums, times, verdict))
