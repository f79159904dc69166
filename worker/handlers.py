"""What a worker does with each kind of task: render a pilot or final task, or run the scheduling
stage or the verification round of a job. Each handler ends by committing through the queue (idempotent scripts)."""
from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import redis

from renderer import job as rjob
from renderer import pilot_rounds
from renderer import sparse_pilot as sparse
from renderer.accum import PilotSums, SampleSums
from renderer.emitter_edges import edge_moments
from renderer.tasks import longest_first
from renderer.tracer import STREAM_FINAL, STREAM_PILOT, TraceSettings, render_task
from service import keys
from service.assembly import merge_results, pack_result, read_results, write_merged
from service.codec import pack_arrays
from service.jobspec import JobSpec
from service.scheduling import (FinalPlan, TaskSpec, check_fields, cut_final, first_round_limit, fit_tasks,
                                pilot_value_fields, plan_final, stored_check, stored_pilot_values, task_limit)
from worker.queue import Delivery, Queue
from worker.scenes import SceneCache


class HandBack(Exception):
    """Stop requested (SIGTERM): give the task back at once instead of finishing it."""


class Abandon(Exception):
    """Nothing left to do for this task (committed by another worker, or its job ended)."""


@dataclass(frozen=True)
class JobInfo:
    spec: JobSpec
    width: int
    height: int

    @property
    def n_pixels(self) -> int:
        return self.width * self.height


def load_job(r: redis.Redis, job_id: str) -> JobInfo:
    """The immutable part of a job (spec and size); LookupError if the job is gone."""
    spec, width, height = r.hmget(keys.job(job_id), ["spec", "width", "height"])
    if spec is None:
        raise LookupError(f"job {job_id} does not exist")
    return JobInfo(JobSpec.model_validate_json(spec), int(width), int(height))


def sample_chunks(sample_count: np.ndarray, max_samples: int) -> list[slice]:
    """Consecutive slices of whole pixels with at most max_samples samples each (a pixel with more
    samples than that is a chunk of its own)."""
    if sample_count.shape[0] and int(sample_count.sum()) <= max_samples:  # most tasks: one chunk
        return [slice(0, sample_count.shape[0])]
    out, start, used = [], 0, 0
    for i, c in enumerate(sample_count.tolist()):
        if used and used + c > max_samples:
            out.append(slice(start, i))
            start, used = i, 0
        used += c
    if start < sample_count.shape[0]:
        out.append(slice(start, sample_count.shape[0]))
    return out


def concat(parts: list, cls):
    """Concatenate per-pixel accumulators of consecutive pixel chunks (one chunk: itself)."""
    if len(parts) == 1:
        return parts[0]
    return cls(**{f.name: np.concatenate([getattr(p, f.name) for p in parts])
                  for f in dataclasses.fields(cls)})


@dataclass
class Context:
    """What a handler needs from its worker. `checkpoint(d, job_state=True)` raises HandBack or
    Abandon (job_state: also read the job's state from Redis, to notice a cancellation)."""

    r: redis.Redis
    queue: Queue
    scenes: SceneCache
    job: Callable[[str], JobInfo]
    checkpoint: Callable[[Delivery, bool], None]


def render(ctx: Context, d: Delivery) -> str:
    """Render a pilot or final task in chunks, then commit it. Returns the commit outcome."""
    info = ctx.job(d.job_id)
    scene, compiled = ctx.scenes.get(info.spec.scene_id)
    raw = ctx.queue.task_spec(d)
    if raw is None:
        raise LookupError(f"task {d.task_id} of job {d.job_id} has no stored spec")
    task = TaskSpec.unpack(raw)
    pilot = d.kind == keys.KIND_PILOT
    settings = TraceSettings(max_depth=scene.max_depth)
    sums, trees = [], []
    for i, sl in enumerate(sample_chunks(task.sample_count, keys.RENDER_CHUNK_SAMPLES)):
        ctx.checkpoint(d, i > 0)  # START has just read the job's state for the first chunk
        res = render_task(compiled, task.pixels[sl], task.sample_start[sl], task.sample_count[sl],
                          None if task.rates is None else task.rates[sl], seed=info.spec.seed,
                          stream=STREAM_PILOT if pilot else STREAM_FINAL, settings=settings,
                          pilot=pilot)
        sums.append(res.sums)
        trees.append(res.pilot)
    total = concat(sums, SampleSums)
    tree = concat(trees, PilotSums) if pilot and trees and trees[0] is not None else None
    blob = pack_result(task.pixels, total, tree)
    return ctx.queue.commit(d, d.kind, blob, int(total.rays.sum()))


def plan_arrays(plan: FinalPlan, pilot: SampleSums | None = None,
                times: dict[str, float] | None = None) -> dict[str, bytes]:
    """The plan as a Redis hash (one packed array per field, the predicted error as text).
    Tolerance plans add var_pixel (predicted variance of each pixel's mean), the number of rate
    levels and renderer.job.summary's numbers (JSON, without the final stage)."""
    out = {name: pack_arrays({name: getattr(plan, name)})
           for name in ("sample_start", "samples", "cost")}
    if plan.rates is not None:
        out["rates"] = pack_arrays({"rates": plan.rates})
    out["predicted_error"] = repr(plan.predicted_error)
    if plan.schedule is not None:
        out["var_pixel"] = pack_arrays({"var_pixel": np.asarray(plan.schedule.plan.var_pixel, np.float64)})
        out["levels"] = str(int(plan.schedule.levels))
        out.update(check_fields(plan.schedule))
        if pilot is not None:  # without them the verification task merges the pilot's results
            out.update(pilot_value_fields(pilot))
        pilot = pilot if pilot is not None else SampleSums.zeros(plan.samples.shape[0])
        out["summary"] = json.dumps(rjob.summary(plan.schedule, pilot, None, times or {}),
                                    default=lambda v: v.item() if isinstance(v, np.generic) else str(v))
    return out


def sparse_round_rows(info: JobInfo, ids: list[str]) -> np.ndarray | None:
    """The sparse round's sampled pixels (renderer.sparse_pilot) where the pilot results among
    these task ids are that round's alone, else None: the merge then gathers them into compact
    sums, as the local render does, not into image-order zeros (~1 GB at 2048^2)."""
    if info.spec.tolerance is None:
        return None
    k = pilot_rounds.sparse_round_tasks(info.width, info.height, info.spec.job_settings())
    pilot = sum(1 for i in ids if i.startswith("p"))
    return sparse.sampled_pixels(info.width, info.height) if k and pilot == k else None


def pack_tasks(ids: list[str], tasks: list) -> dict[str, bytes]:
    """Task specs (TaskSpec or renderer Task) by id, packed, for the queueing scripts to write
    (worker/lua.py QUEUE_*: only once their guard has passed, so a stale delivery writes none)."""
    return {i: TaskSpec(t.pixels, t.sample_start, t.sample_count, t.rates).pack()
            for i, t in zip(ids, tasks)}


def plan_geometry(ctx: Context, info: JobInfo, pilot) -> tuple:
    """(edges, classes): a tolerance job's emitter outlines (renderer.emitter_edges.edge_moments,
    measured on the job's scene with its seed) and its sparse grid's block classes
    (renderer.job.block_classes, where the merged `pilot` is the sparse round alone), the same
    bytes as the local renderer's; (None, None) for an spp job. What plan_final takes besides the
    pilot, wherever the farm plans (the scheduling task, and the verification task re-planning)."""
    if info.spec.tolerance is None:
        return None, None
    _, compiled = ctx.scenes.get(info.spec.scene_id)
    return (edge_moments(compiled, info.spec.seed),
            rjob.block_classes(compiled, pilot, info.width, info.height, info.spec.job_settings()))


def schedule(ctx: Context, d: Delivery) -> str:
    """The scheduling stage: merged pilot -> plan -> final tasks, queued exactly once; or, for a
    tolerance job whose pilot is too small (renderer.pilot_rounds.more_pilot, as the local renderer
    decides), one more pilot round, queued exactly once per round (ids continuing p<n>). The
    plan and the task specs are written by the queueing script itself, after its guard: a
    stale or cancelled scheduler writes nothing."""
    info = ctx.job(d.job_id)
    ctx.checkpoint(d, False)  # the job's state: START has just read it
    t0 = time.perf_counter()
    pilot_results = read_results(ctx.r, d.job_id, "p")
    merged = merge_results(pilot_results, info.n_pixels, image=False,  # the plan needs only the pilot's
                           pilot_rows=sparse_round_rows(info, pilot_results.ids))
    if info.spec.tolerance is not None:
        more = pilot_rounds.more_pilot(merged.pilot, info.width, info.height, info.spec.job_settings(),
                                       ctx.scenes.get(info.spec.scene_id)[1].emits)
        if len(pilot_results) + len(more) > task_limit(info.spec):
            # the pilot stage keeps to the stage limit too: it stops growing there and the plan is
            # made from the pilot so far (the Jensen factor and the verification round answer for
            # a smaller pilot's noise), as the final stage's cut is made coarser (fit_tasks)
            more = []
        if more:
            # ids from the results read: a stale delivery that read part of a later round gets
            # ids of queued tasks, which is why the specs go in the guarded script, not before it
            ids = [f"p{len(pilot_results) + i}" for i in range(len(more))]
            ctx.checkpoint(d)
            ok = ctx.queue.queue_pilot(d, info.spec.priority, ids, len(pilot_results),
                                       specs=pack_tasks(ids, more))
            return "pilot-round" if ok else "duplicate"
    tree = merged.tree if merged.tree is not None else PilotSums.zeros(info.n_pixels, 0)
    plan = plan_final(info.spec, info.width, info.height, merged.pilot, tree,  # the error metric's hook (service/scheduling.py)
                      *plan_geometry(ctx, info, merged.pilot))
    verify = plan.job is not None and plan.job.verify.enabled
    tasks = cut_final(plan, info.width, info.height, info.spec.tile_size,
                      first_round_limit(task_limit(info.spec), verify))
    times = {"scheduling": time.perf_counter() - t0}
    ids = [f"f{i}" for i in range(len(tasks))]
    ctx.checkpoint(d)
    # Queued longest predicted first (renderer.tasks.longest_first): the small remainders go last,
    # so the workers run out of final tasks together. Merging stays in task-number order.
    queued = [ids[i] for i in longest_first(tasks, plan.cost)]
    ok = ctx.queue.queue_final(d, info.spec.priority, queued, plan.predicted_rays, plan.predicted_error,
                               verify, len(pilot_results), specs=pack_tasks(ids, tasks),
                               plan=plan_arrays(plan, merged.pilot, times))
    return "scheduled" if ok else "duplicate"


def verify(ctx: Context, d: Delivery) -> str:
    """The verification round (renderer.verify): the merged final stage against the plan, then the
    top-up tasks queued as more final tasks (ids continuing the final numbering), exactly once.

    The plan is the one the scheduling task stored (service.scheduling.stored_check: the same
    arrays renderer.job.schedule computed, which is what gives the verdict the Schedule the local
    renderer has), with the pilot's values (stored_pilot_values), so only the final results are
    read; a plan hash without them is planned again from the pilot results (the same bytes). A
    top-up that would take the job over limits.max_rays is not run (the verdict says so);
    limits.max_spp caps each pixel's top-up (a cap that depends on N alone keeps it unbiased)."""
    info = ctx.job(d.job_id)
    ctx.checkpoint(d, False)
    job = info.spec.job_settings()
    fields = {k.decode(): v for k, v in ctx.r.hgetall(keys.job_plan(d.job_id)).items()}
    stored = stored_check(fields)
    # the pilot's camera samples, whose values the round's weights use: the plan's copy of them,
    # so only the final results are read; or merged from the pilot's results (a plan hash without
    # them), with its ray-tree sums only if the plan must be made again
    pilot = stored_pilot_values(fields) if stored is not None else None
    if pilot is not None:
        results = read_results(ctx.r, d.job_id, "f")
        merged = merge_results(results, info.n_pixels, include_pilot=False, pilot=False)
    else:
        results = read_results(ctx.r, d.job_id)
        merged = merge_results(results, info.n_pixels, include_pilot=False, tree=stored is None,
                               pilot_rows=sparse_round_rows(info, results.ids))
        pilot = merged.pilot
    if stored is not None:
        plan, I = stored
    else:
        tree = merged.tree if merged.tree is not None else PilotSums.zeros(info.n_pixels, 0)
        final_plan = plan_final(info.spec, info.width, info.height, pilot, tree, *plan_geometry(ctx, info, pilot))
        plan, I = final_plan.schedule.plan, final_plan.schedule.I
    verdict = rjob.check(merged.sums, pilot, plan, I, job, info.width, info.height)
    extra, limited = verdict.extra, None
    if info.spec.limits.max_spp is not None:
        extra = np.minimum(extra, np.maximum(info.spec.limits.max_spp - verdict.first, 0))
    rays = int(np.ceil(np.sum(extra * plan.cost_sample)))
    # the final stage's predicted rays: its first round's (renderer.reallocate), or the whole plan's
    # (the same sum as the plan's total_rays when first is the plan's N)
    so_far = int(np.ceil(np.sum(verdict.first * plan.cost_sample)))
    if info.spec.limits.max_rays is not None and so_far + rays > info.spec.limits.max_rays:
        extra, rays, limited = np.zeros_like(extra), 0, "limits.max_rays"
    base = int(ctx.r.hget(keys.job(d.job_id), "final_total") or 0)
    room = task_limit(info.spec) - base  # the top-up tasks join the final stage's
    if room <= 0 and extra.any():
        extra, rays, limited = np.zeros_like(extra), 0, "limits.max_tasks"
    verdict = dataclasses.replace(verdict, extra=extra)
    tasks = fit_tasks(lambda j: rjob.topup_tasks(plan, verdict, info.width, info.height, j), job,
                      extra, plan.cost_sample, max(room, 1))
    ids = [f"f{base + i}" for i in range(len(tasks))]
    ctx.checkpoint(d)
    queued = [ids[i] for i in longest_first(tasks, plan.cost_sample)]
    summary = {**verdict.summary(), "skipped_for": limited}
    # the job's predicted final rays were the whole plan's; now they are what the rounds render
    predicted = int(np.ceil(plan.total_rays))  # FinalPlan.predicted_rays of the scheduling task
    ok = ctx.queue.queue_topup(d, info.spec.priority, queued, so_far + rays - predicted,
                               json.dumps(summary), specs=pack_tasks(ids, tasks))
    if ok:
        # the first round's merge, for the outputs to start from (service.assembly.write_merged),
        # written after the top-up is queued, while the other workers render it. This delivery's
        # commit was the job's one, so the final results it read were the whole first round
        done = sorted(int(k[1:]) for k in results.ids if k.startswith("f"))
        if done == list(range(len(done))):
            write_merged(ctx.r, keys.job_image(d.job_id), merged.sums, len(done), ctx.queue.retention)
            if ctx.r.hget(keys.job(d.job_id), "state") in (keys.CANCELLED.encode(), None):
                # a cancel since the top-up was queued deleted the job's keys before this wrote
                # the merge (a QA sweep: 2 of 4 cancels in verification left it behind); a cancel
                # after this read deletes it itself
                ctx.r.delete(keys.job_image(d.job_id))
    return "verified" if ok else "duplicate"


HANDLERS: dict[str, Callable[[Context, Delivery], str]] = {
    keys.KIND_PILOT: render,
    keys.KIND_FINAL: render,
    keys.KIND_SCHEDULE: schedule,
    keys.KIND_VERIFY: verify,
}
