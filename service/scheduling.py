"""How a job is cut into tasks: pilot tiles, the final plan, and final tasks of equal predicted cost.

Pure functions over arrays; the API calls `pilot_tasks` when a job is created and the worker that
takes a job's scheduling task calls `plan_final` then `cut_final` (worker/handlers.py).

Pixel ids are flat, row * width + col, row 0 = top. Tasks are numbered in the order their results
must be merged: a pixel whose samples are split over several tasks has its sample ranges in
increasing order of task number, which is what makes the merged image independent of the order
in which results arrive (service/assembly.py merges by task number).
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

import numpy as np

from renderer import job as rjob
from renderer import pilot_rounds
from renderer.accum import PilotSums, SampleSums
from renderer.budget import Plan
from renderer.emitter_edges import EdgeMoments
from renderer.tasks import tile_order, tile_pixels
from service.codec import pack_arrays, unpack_arrays
from service.jobspec import JobSpec


@dataclass(frozen=True)
class TaskSpec:
    """One render task: pixels (n,) int64, sample_start (n,) int64, sample_count (n,) int64,
    rates (n, L) float64 or None (uniform path tracing), as `render_task` takes them."""

    pixels: np.ndarray
    sample_start: np.ndarray
    sample_count: np.ndarray
    rates: np.ndarray | None = None

    def pack(self) -> bytes:
        arrays = {"pixels": self.pixels, "sample_start": self.sample_start,
                  "sample_count": self.sample_count}
        if self.rates is not None:
            arrays["rates"] = self.rates
        return pack_arrays(arrays)

    @classmethod
    def unpack(cls, data: bytes) -> "TaskSpec":
        a = unpack_arrays(data)
        return cls(a["pixels"], a["sample_start"], a["sample_count"], a.get("rates"))

    @property
    def samples(self) -> int:
        return int(self.sample_count.sum())


@dataclass(frozen=True)
class FinalPlan:
    """The scheduling stage's output, per pixel of the whole image (P = width * height):

    sample_start (P,) int64   first camera sample index of the final stage (final RNG stream)
    samples      (P,) int64   final camera samples N_p
    rates        (P, L) float64 rates r_1..r_L per pixel, or None (uniform path tracing)
    cost         (P,) float64 predicted rays per final camera sample C_p (>= 1)
    predicted_error: the plan's predicted error in the tolerance's mode, None for uniform jobs
    """

    sample_start: np.ndarray
    samples: np.ndarray
    rates: np.ndarray | None
    cost: np.ndarray
    predicted_error: float | None = None
    # Tolerance jobs: the renderer's scheduling result and settings (cut_final cuts with them, the
    # plan hash stores var_pixel and the summary); None for uniform jobs.
    schedule: rjob.Schedule | None = field(default=None, compare=False)
    job: rjob.JobSettings | None = field(default=None, compare=False)

    @property
    def predicted_rays(self) -> int:
        if self.schedule is not None:
            return int(np.ceil(self.schedule.plan.total_rays))
        return int(np.ceil(np.sum(self.samples * self.cost)))


class PlanRefused(ValueError):
    """The plan cannot be run (e.g. its predicted rays exceed the job's limit): fail the job now."""


# --- pilot -----------------------------------------------------------------------------------------
def pilot_rates(spec: JobSpec, n: int) -> np.ndarray | None:
    """Pilot spawning rates m_1..m_L for n pixels, (n, L), or None for a uniform pilot.

    Tolerance jobs: the renderer's pilot rates (renderer.job.JobSettings.pilot_rates) on every
    pixel; uniform jobs: None, a uniform pass of pilot_spp camera samples."""
    if spec.tolerance is None:
        return None
    return np.tile(np.asarray(spec.job_settings().pilot_rates, np.float64), (n, 1))


def pilot_tasks(spec: JobSpec, width: int, height: int) -> list[TaskSpec]:
    """One task per tile: camera samples [0, pilot_spp) of each pixel (pilot RNG stream).
    Tolerance jobs take exactly renderer.pilot_rounds.pilot_tasks (same tiles, counts and rates)."""
    if spec.tolerance is not None:
        return [TaskSpec(t.pixels, t.sample_start, t.sample_count, t.rates)
                for t in pilot_rounds.pilot_tasks(width, height, spec.job_settings())]
    tasks = []
    for pix in tile_pixels(width, height, spec.tile_size):
        n = pix.shape[0]
        tasks.append(TaskSpec(pix, np.zeros(n, np.int64), np.full(n, spec.pilot_spp, np.int64),
                              pilot_rates(spec, n)))
    return tasks


# --- scheduling ------------------------------------------------------------------------------------
def planner_available() -> bool:
    """Whether tolerance jobs can be planned in this build (the API refuses them otherwise)."""
    return True


def plan_final(spec: JobSpec, width: int, height: int, pilot: SampleSums, tree: PilotSums,
               edges: EdgeMoments | None = None, classes: np.ndarray | None = None) -> FinalPlan:
    """THE call into the error metric, run once per job by the worker that takes its scheduling
    task. pilot: the merged pilot camera-sample sums, tree: the merged pilot ray-tree sums, both
    for the whole image in pixel id order (P = width * height rows).

    Uniform jobs (spp) plan the remaining spp - pilot.spp samples everywhere, costed with the
    pilot's measured rays per camera sample. Tolerance jobs will call the renderer's planner here
    (pilot sums, tree, pilot rates, width, height, tolerance -> rates, N, cost per pixel, predicted
    error) and wrap its result in a FinalPlan. edges: a tolerance job's emitter outlines
    (renderer.emitter_edges.edge_moments of the job's scene and seed, as the local renderer
    measures them); classes: its sparse grid's block classes (renderer.job.block_classes of the
    job's scene, likewise), None where the pilot is not the sparse round alone."""
    if spec.tolerance is not None:
        return plan_tolerance(spec, width, height, pilot, tree, edges, classes)
    cost = np.maximum(pilot.rays / np.maximum(pilot.count, 1), 1.0)
    samples = np.full(width * height, spec.spp - spec.pilot_spp, np.int64)
    plan = FinalPlan(sample_start=np.zeros_like(samples), samples=samples, rates=None, cost=cost)
    check_limits(spec, plan)
    return plan


def plan_tolerance(spec: JobSpec, width: int, height: int, pilot: SampleSums,
                   tree: PilotSums, edges: EdgeMoments | None = None,
                   classes: np.ndarray | None = None) -> FinalPlan:
    """renderer.job.schedule on the merged pilot of the whole image (pixel order), as the local
    renderer runs it; the final samples use the final RNG stream from sample 0."""
    job = spec.job_settings()
    levels = len(job.pilot_rates)
    if tree.levels != levels:
        raise PlanRefused(f"the pilot results carry {tree.levels} rate levels, the job has {levels}")
    sched = rjob.schedule(pilot, tree, width, height, job, edges, classes)
    p = sched.plan
    samples = np.asarray(p.N, np.int64)
    plan = FinalPlan(sample_start=np.zeros_like(samples), samples=samples,
                     rates=np.asarray(p.rates, np.float64), cost=np.asarray(p.cost_sample, np.float64),
                     predicted_error=float(p.predicted_error), schedule=sched, job=job)
    check_limits(spec, plan)
    return plan


# What the verification task reads of the schedule besides the plan hash's samples, cost, rates
# and var_pixel (renderer.job.check): stored by the scheduling task, so that the verification
# does not plan again (~90 ms at 192^2 on one core, with the other workers idle: nothing else of
# the job is queued while it runs)
CHECK_ARRAYS = ("tau", "var_sample")


def check_fields(sched: "rjob.Schedule") -> dict[str, bytes]:
    """The plan hash's fields for the verification round: CHECK_ARRAYS, the pixel values I
    (LevelStats.I) and the plan's scalars (JSON; floats round-trip exactly)."""
    p = sched.plan
    out = {name: pack_arrays({name: np.asarray(getattr(p, name), np.float64)}) for name in CHECK_ARRAYS}
    out["I"] = pack_arrays({"I": np.asarray(sched.I, np.float64)})
    out["plan_meta"] = json.dumps({
        "total_rays": p.total_rays, "n_at_min": p.n_at_min, "n_at_max": p.n_at_max,
        "n_reoptimised": p.n_reoptimised, "rate_clamps": p.rate_clamps, "mode": p.mode,
        "predicted_error": p.predicted_error})
    return out


def pilot_value_fields(pilot: SampleSums) -> dict[str, bytes]:
    """The plan hash's field for the verification round's pixel values: the merged pilot's sum_rgb
    and count, all renderer.job.check reads of the pilot, compact or in image order as merged.
    The round then reads the final results alone: at 1024^2 a plain pilot's results, with their
    ray-tree sums, are ~260 MB, these 32 bytes a row."""
    return {"pilot_values": pack_arrays({"sum_rgb": pilot.sum_rgb, "count": pilot.count})}


def stored_pilot_values(fields: dict[str, bytes]) -> SampleSums | None:
    """The pilot's sums as pilot_value_fields stored them (the other fields zeros, never read by
    the check); None if the hash lacks them (a plan stored by an older worker)."""
    if "pilot_values" not in fields:
        return None
    a = unpack_arrays(fields["pilot_values"])
    rgb, count = a.get("sum_rgb"), a.get("count")
    if (rgb is None or count is None or count.ndim != 1 or rgb.shape != (count.shape[0], 3)
            or rgb.dtype != np.float64 or count.dtype != np.int64):
        return None
    sums = SampleSums.zeros(count.shape[0])
    sums.sum_rgb, sums.count = rgb, count
    return sums


def stored_check(fields: dict[str, bytes]) -> tuple[Plan, np.ndarray] | None:
    """(plan, I) as the scheduling task stored them (check_fields and plan_arrays), the same
    arrays renderer.job.schedule computed; None if the hash lacks them (a plan stored by an older
    worker: the verification then plans again)."""
    need = ("samples", "cost", "rates", "var_pixel", "I", "plan_meta", *CHECK_ARRAYS)
    if any(k not in fields for k in need):
        return None
    a = {k: unpack_arrays(fields[k])[k] for k in need if k != "plan_meta"}
    meta = json.loads(fields["plan_meta"])
    plan = Plan(rates=a["rates"], N=a["samples"], tau=a["tau"], var_sample=a["var_sample"],
                var_pixel=a["var_pixel"], cost_sample=a["cost"], **meta)
    return plan, a["I"]


def check_limits(spec: JobSpec, plan: FinalPlan) -> None:
    """Refuse a plan over the job's limits, naming the predicted figure. A plan whose pixels hit
    the renderer's own cap of camera samples (BudgetSettings.n_max, the farm's MAX_SPP by default)
    and so miss the tolerance is over it too: it needs more than the cap, which it was clamped to."""
    if spec.limits.max_spp is not None and int(plan.samples.max(initial=0)) > spec.limits.max_spp:
        raise PlanRefused(f"the plan needs {int(plan.samples.max())} camera samples in a pixel, "
                          f"over limits.max_spp = {spec.limits.max_spp}")
    if spec.limits.max_rays is not None and plan.predicted_rays > spec.limits.max_rays:
        raise PlanRefused(f"the plan predicts {plan.predicted_rays} rays, over limits.max_rays = "
                          f"{spec.limits.max_rays}")
    p = plan.schedule.plan if plan.schedule is not None else None
    if p is not None and p.n_at_max and p.predicted_error > spec.tolerance.value:
        raise PlanRefused(f"the plan needs more than the cap of {plan.job.budget.n_max} camera samples in "
                          f"{p.n_at_max} pixels: at the cap the predicted {p.mode} is {p.predicted_error:.3g}, "
                          f"not the {spec.tolerance.value:.3g} asked for; raise the tolerance")


def task_limit(spec: JobSpec) -> int:
    """The most tasks a stage of this job may have: limits.max_tasks (the API stores the farm's
    MAX_TASKS there, service/routers/jobs.py farm_limits), else the farm's default."""
    if spec.limits.max_tasks is not None:
        return spec.limits.max_tasks
    from service.settings import Settings
    return Settings.model_fields["max_tasks"].default


def first_round_limit(limit: int, verify: bool) -> int:
    """Tasks the scheduling stage's cut may take of a stage limit: all of it, or, if the
    verification round may add top-up tasks to the same (final) stage, the larger half, leaving
    the rest for them (the limit only binds on jobs cut into more tasks than that)."""
    return limit - limit // 2 if verify else limit


def fit_tasks(cut, job: "rjob.JobSettings", N: np.ndarray, cost: np.ndarray, limit: int) -> list:
    """cut(job) (renderer.job.final_tasks or topup_tasks with these settings), made coarser until
    it gives at most `limit` tasks: a tiny task_rays would otherwise make thousands or millions of
    final tasks. renderer.job.cut_tasks closes a task every `size` predicted rays, so it makes at
    most ceil(total / size) tasks, two more with its tail split (JobSettings.split_tail): the
    size is raised to total / limit before cutting, without the split (rounding may leave one
    over: then doubled). The job's own settings are kept where they fit."""
    total = float(np.sum(N * np.maximum(cost, 1.0)))
    if total > 0 and total / job.task_rays > limit - 3 or job.min_tasks > limit:
        job = dataclasses.replace(job, task_rays=max(job.task_rays, total / limit * (1 + 1e-9), 1.0),
                                  min_tasks=min(job.min_tasks, limit), split_tail=False)
    for _ in range(64):
        tasks = cut(job)
        if len(tasks) <= limit:
            return tasks
        job = dataclasses.replace(job, task_rays=2 * job.task_rays, min_tasks=1, split_tail=False)
    raise PlanRefused(f"the final stage cannot be cut into {limit} tasks or fewer (limits.max_tasks)")


def cut_final(plan: FinalPlan, width: int, height: int, tile: int,
              max_tasks: int | None = None) -> list[TaskSpec]:
    """Final tasks of roughly equal predicted cost sum(N_p * C_p): as many tasks as pilot tiles,
    and never more than max_tasks (None: no limit).

    Pixels are walked tile by tile (locality for the Embree caches) and cut where the running cost
    crosses a multiple of the target, so a tile of expensive pixels becomes several tasks of few
    pixels. A pixel costing more than half a task is split into sample ranges of at most half a
    task each, and each piece goes to the task its cost midpoint falls in: every task then costs
    at most 1.5 targets.

    Tolerance plans are cut by renderer.job.final_tasks, exactly as the local renderer cuts them
    unless that makes more than max_tasks (then coarser, fit_tasks: same samples, fewer tasks)."""
    if plan.schedule is not None:
        p, cut = plan.schedule.plan, lambda job: rjob.final_tasks(plan.schedule.plan, width, height, job)
        tasks = (cut(plan.job) if max_tasks is None else
                 fit_tasks(cut, plan.job, rjob.final_samples(p, plan.job), p.cost_sample, max_tasks))
        return [TaskSpec(t.pixels, t.sample_start, t.sample_count, t.rates) for t in tasks]
    order = tile_order(width, height, tile)
    n_samples = plan.samples[order]
    keep = n_samples > 0
    order, n_samples = order[keep], n_samples[keep]
    if order.size == 0:
        return []
    c = plan.cost[order]
    n_tasks = -(-width * height // (tile * tile))
    if max_tasks is not None:  # the cut makes at most n_tasks tasks
        n_tasks = min(n_tasks, max_tasks)
    target = max(float(np.sum(n_samples * c)) / n_tasks, 1.0)
    # Split expensive pixels into k pieces of consecutive sample ranges.
    k = np.maximum(np.ceil(n_samples * c / (0.5 * target)), 1).astype(np.int64)
    k = np.minimum(k, n_samples)
    pix = np.repeat(order, k)
    piece = np.arange(pix.shape[0]) - np.repeat(np.cumsum(k) - k, k)  # index of the piece in its pixel
    per = np.repeat(n_samples // k, k)
    extra = np.repeat(n_samples % k, k)
    count = per + (piece < extra)  # the first n % k pieces take one more sample
    start = plan.sample_start[pix] + piece * per + np.minimum(piece, extra)
    cost = count * np.repeat(c, k)
    bins = np.floor((np.cumsum(cost) - 0.5 * cost) / target).astype(np.int64)
    # Two pieces of one pixel in one bin become one row again (a task lists a pixel once).
    same = np.r_[False, (pix[1:] == pix[:-1]) & (bins[1:] == bins[:-1])]
    if same.any():
        head = np.flatnonzero(~same)
        count = np.add.reduceat(count, head)
        pix, start, bins = pix[head], start[head], bins[head]
    bounds = np.flatnonzero(np.diff(bins)) + 1
    tasks = []
    for sl in np.split(np.arange(pix.shape[0]), bounds):
        p = pix[sl]
        rates = None if plan.rates is None else plan.rates[p]
        tasks.append(TaskSpec(p, start[sl], count[sl], rates))
    return tasks
