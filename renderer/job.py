"""Rendering to a tolerance: the two stages (pilot, then final) as pure functions over arrays.

The local renderer (`tolfarm render`) and the farm run exactly these functions; only who renders
the tasks differs. Stage 1 renders `pilot_tasks` (pilot rates m_i, stream STREAM_PILOT); the
scheduling step (`schedule`) turns the merged pilot sums into a Plan (rates and camera samples N
per pixel, renderer.budget) and `final_tasks` cuts the final work into tasks of about equal
predicted cost; stage 2 renders them; `check` (renderer.verify) measures the final samples'
spread against the plan and, where the image falls short of the tolerance, `topup_tasks` adds
samples in one more round; `assemble` merges them into the image. An image_relmse or
pixel_relative job's stage 2 renders about half the plan, and `check` allocates the rest from what
it measured (renderer.reallocate): the plan's N comes from a 2-8 sample pilot, the second round's
from tens to hundreds of final samples per pixel.

The pilot's samples are not merged into the image: N depends on the pilot's values, so any
weight between pilot and final samples would depend on them too (method.md (h), hard case 14).
They are used for the statistics only, and their cost is reported as the pilot's share.
Tried (commit 70ec9dd, reverted): weights that are independent of the pixel's own pilot by
construction (from its 3 x 3 neighbours' first-round samples, the pixel left out; a z-test over
1500 seeds of heavy-tailed pixels gave z = -1.6, the own-pilot inverse-variance weight z = -76).
It planned 7-8% fewer final rays on the boxes and 79% fewer on the low mountain at relMSE 1e-3,
but measured no faster to the target (bench/efficiency.py --size 128, same run: Cornell 0.91x
against 0.92x uniform's speed, radiosity 1.06x against 1.06x, low mountain 0.101 s against
0.086 s over 7 interleaved pairs): a fixed weight cannot be lowered once a firefly lands in the
pilot (one dark Cornell pixel at weight 0.89 took 0.9x the whole relMSE budget, and the second
round then quadrupled the final stage), and the pilot's per-channel error was up to 6x its scalar
prediction on the coloured walls, which the rounds made up for with final samples.

The pilot stage's rounds (its tasks, the sparse round, when it grows) are renderer.pilot_rounds.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from .accum import PilotSums, SampleSums
from .budget import BudgetSettings, Plan, Tolerance, plan
from .accum_kernels import outputs_into
from .cut_kernels import cut_pieces
from .emitter_edges import EdgeMoments, floors_on, outline_cells
from .pilot import LevelStats, PilotSettings, choose_levels, level_stats
from .rates import RateSettings
from . import sparse_pilot as sparse
from .sparse_pilot import is_sparse
from .pilot_rounds import may_take_two_rounds, pilot_hits, pilot_rounds, pilot_spp_of, sparse_first
from .tasks import Task, longest_first, tile_order
from .tracer import STREAM_FINAL
from .reallocate import first_round, measured_relmse, measured_var_sample, reallocate, resize_pixels
from .verify import (Verdict, VerifySettings, error_weights, first_round_plan, measured_terms, pixel_values,
                     target_figure, verify)

# the largest product of the pilot's rates: 16 levels of 2, the deepest the API's pilot.rates takes
MAX_PILOT_FANOUT = 2 ** 16


@dataclass(frozen=True)
class JobSettings:
    """What a render-to-tolerance job needs besides the scene."""

    tolerance: Tolerance
    # pilot camera samples per pixel and m_1..m_L, rays spawned per i-th intersection in the pilot.
    # Measured (bench/efficiency.py, same run, relMSE 1e-3 Cornell / 1e-4 low mountain): pilot
    # 8:(3,2,2) took 17% / 34% of the time, 6:(2,2) 6% / ~8%, 4:(2,2) 2% / 11%, and 6:(2,2) was
    # fastest on the Cornell box (1.53x uniform vs 0.72x, one run on a loaded machine); the
    # Jensen factor (renderer.budget) pays for the smaller pilot's noise in N.
    pilot_spp: int = 4
    pilot_rates: tuple[int, ...] = (2, 2)
    # The pilot is sized to the job as well (module docstring): a bigger pilot gives a better plan
    # (less noise in N), which pays only where the final stage dwarfs the pilot. The first round
    # has pilot_spp samples; rounds double it up to cost_pilot_spp while the final stage is
    # predicted (final_rays_estimate) to cost more than pilot_cost_ratio times the pilot so far.
    # Measured (bench/efficiency.py --size 128, relMSE 1e-3, time to target over uniform's, same
    # run, median of 3-5): low mountain (final ~ the pilot) pilot 3 / 4 / 6 / 8: 0.37 / 0.36 /
    # 0.33 / 0.28x; Cornell box (final ~20x the pilot at 4) 4 / 6 / 8 / 12: 1.00 / 1.02 / 1.01 /
    # 1.02x; radiosity box (~28x) 4 / 6 / 8 / 12: 1.03 / 1.08 / 1.07 / 1.05x. Those were one-round
    # final stages; with two (renderer.reallocate) the growth no longer paid (module docstring)
    # and jobs that may take two rounds (image_relmse, pixel_relative) keep pilot_spp.
    cost_pilot_spp: int = 8
    pilot_cost_ratio: float = 10.0
    # A job that may take two rounds (may_take_two_rounds) starts its pilot at min(this,
    # pilot_spp) samples and grows it to pilot_spp by the same cost rule: where the final stage is
    # small a 4-sample pilot is a large share of the job. Measured (time x achieved relMSE over
    # the target, a 2-sample against a 4-sample pilot, medians of 3-5 interleaved): Cornell
    # 512^2 at 0.01 2.64 / 3.13, 256^2 at 0.01 0.78 / 0.85, low mountain 128^2 at 1e-3 0.073 /
    # 0.076 (these stay at 2); but Cornell 128^2 at 1e-3 1.225 / 1.221, radiosity box 1.18 /
    # 1.13, gap_room 2.13 / 1.99, low mountain at 1e-4 0.226 / 0.220 (these grow to 4)
    two_round_start_spp: int = 2
    # ... and on an image of at least renderer.sparse_pilot.MIN_SIDE pixels a side it starts one
    # step lower still: the sparse round, two samples per block of 2 x 2 pixels (larger blocks on
    # a large image), planned on the blocks (renderer.sparse_pilot). It is completed to the
    # two_round_start_spp pilot where the final stage is predicted (final_rays_estimate, on the
    # blocks) to cost more than sparse_cost_ratio times that pilot: there a block plan cost ~6% more final rays than the plain pilot's, more
    # than the pilot it saves. Measured with 2 x 2 blocks (/tmp A/B, interleaved, medians of
    # 2-7), total time plain -> always sparse, the estimate's ratio (final over the sparse round,
    # a quarter of the plain pilot) in brackets; achieved relMSE within 0.04 of the plain job's:
    #   low mountain 128^2 7e-4 (9):   65.4 -> 54.9 ms     high mountain (16):  87.0 -> 77.2 ms
    #   low mountain 1e-4 (58):        260 -> 218 ms       Cornell 3e-3 (25):   310 -> 319 ms
    #   radiosity box 3e-3 (40):       350 -> 348 ms       Cornell 7e-4 (105):  1.03 -> 1.08 s
    #   radiosity box 7e-4 (172):      1.41 -> 1.44 s      Cornell 512^2 at 0.01 (7): 1.90 -> 1.64 s
    #   Cornell 1024^2 at 0.01 (7):    8.15 -> 6.70 s      radiosity box 256^2 0.01 (12): 529 -> 449 ms
    # so the rule keeps it up to 60 / 4 = 15 plain pilots, and completes both boxes at 7e-4
    # (1.18 -> 1.14 s and 1.37 -> 1.37 s with the rule: the sparse round's own cost is within the
    # noise). Larger images take larger blocks (sparse_pilot.block_size) and save more.
    sparse_pilot: bool = True
    sparse_cost_ratio: float = 15.0
    # a plan on the sparse round's blocks pools V_0 within the blocks' geometric classes
    # (renderer.sparse_pilot.corner_classes, renderer.pilot.PilotSettings.class_window)
    class_pooling: bool = True
    # The adaptive pilot (module docstring): rounds doubling the pilot go on while the image-wide
    # hits (pilot_hits) are below `pilot_hits` and the pilot has fewer than `max_pilot_spp` samples
    # per pixel. 64 = 8 x PilotSettings.prior_hits: one image-wide prior's worth of hits is not
    # enough to spread over the image's windows. Hard case 2 (tiny light, pure path tracing, 12^2):
    # 8 x (3,2,2) sees 1-5 hits, 6 x (2,2) (the default then) fewer; grown to 128 they see ~45 and ~20-28,
    # which the hit pooling predicts from (median predicted / measured Var[F] per seed 1.15-2.14
    # over 3 seeds, and 0.93-2.09 over 7; tests/renderer/test_hard_scenes.py). The cap 128 bounds
    # a pilot that keeps missing (a black image) at ~21x the default's samples, ~0.18 M rays on
    # that scene against the final stage's 5-8 M. The example scenes see hundreds to thousands of
    # hits in the first round even at 12^2 pixels (tests/renderer/test_job.py).
    pilot_hits: float = 64.0
    max_pilot_spp: int = 128
    tile: int = 32  # pixels per side of a pilot tile
    task_rays: float = 4e6  # predicted rays per final task (~1 s on one core)
    # ... but at least this many final tasks: a small job's final stage was one task on one core
    # (low mountain 128^2 at relMSE 1e-3: 0.33 M rays) and the Cornell box's 7 tasks left a core
    # idle for an eighth of the stage
    min_tasks: int = 32
    # ... unless that makes them smaller than this many predicted rays (~10 ms on one core): each
    # task costs ~1 ms of its own (one wavefront's Python and Embree calls per level), which a
    # tiny task does not repay (low mountain 128^2 at relMSE 1e-3, 0.34 M rays: final stage
    # 0.092 s in 32 tasks, 0.070 s in 8; median of 3, same run)
    min_task_rays: float = 4e4
    # the last task's worth of predicted rays in three tasks, of 1/2, 1/4 and 1/4 its size (where
    # the smallest is MIN_TAIL_RAYS or more): tasks of the same predicted rays differ in time by
    # their content (the low mountain's six final tasks at 128^2, relMSE 1e-3: 2.4-4.0 ms), and
    # the thread that finished first idled ~2 ms of a 12.5 ms stage. Measured (bench/task_tail.py,
    # 128^2, relMSE 1e-3, medians of 31 jobs, interleaved): low mountain final stage 12.3 -> 11.8
    # ms, job 23.72 -> 22.82; high mountain 23.1 -> 21.8 and 36.55 -> 35.98 ms; the last two
    # tasks' worth split so (a /tmp A/B): 23.1 / 36.9 ms against 23.0 / 36.5; the Cornell box at
    # 4e-3 the same (164 ms). Smaller tasks throughout lost: each costs ~0.1 ms of its own (one
    # wavefront's per-level passes; 32 tasks: the job 23.2 -> 24.2 ms)
    split_tail: bool = True
    rates: RateSettings = field(default_factory=RateSettings)
    budget: BudgetSettings = field(default_factory=BudgetSettings)
    pooling: PilotSettings = field(default_factory=PilotSettings)
    model_levels: bool = True  # choose L from the pilot (False: model every pilot level)
    verify: VerifySettings = field(default_factory=VerifySettings)  # the top-up round (renderer.verify)

    def __post_init__(self):
        if self.pilot_spp < 2:
            raise ValueError("pilot_spp must be >= 2 (a sample variance needs two samples)")
        if not self.pilot_rates or any(int(m) != m or m < 2 for m in self.pilot_rates):
            raise ValueError("pilot_rates must be integers >= 2, one per modelled level")
        # A camera sample's pilot paths multiply by each level's rate: (1000, 1000, 1000) spent 0.6 M
        # rays a camera sample (a pilot of hours at any real size, past the farm's ray limit, which
        # counts one ray a sample), and a rate of 1e30 overflowed the tracer's integer split count
        # into a pilot that split nothing, a silently wrong plan (a bad-input sweep, session 33)
        if math.prod(self.pilot_rates) > MAX_PILOT_FANOUT:  # exact: rates of 10**400 are Python ints
            raise ValueError(f"pilot_rates multiply to more than {MAX_PILOT_FANOUT} paths a camera sample at "
                             "the deepest level (16 levels of rate 2)")
        if self.max_pilot_spp < 2 or not self.pilot_hits >= 0:  # a pilot_spp above it: one round
            raise ValueError("max_pilot_spp must be >= 2 and pilot_hits >= 0")
        if not (self.cost_pilot_spp >= 1 and self.pilot_cost_ratio > 0):
            raise ValueError("cost_pilot_spp must be >= 1 and pilot_cost_ratio > 0")
        if self.two_round_start_spp < 2:
            raise ValueError("two_round_start_spp must be >= 2 (a sample variance needs two samples)")
        if not self.sparse_cost_ratio > 0:
            raise ValueError("sparse_cost_ratio must be > 0")
        if self.tile < 1 or self.task_rays < 1 or self.min_tasks < 1 or not self.min_task_rays >= 0:
            raise ValueError("tile, task_rays and min_tasks must be positive, min_task_rays >= 0")


@dataclass
class Schedule:
    """The scheduling stage's result for the whole image (n = width * height pixels)."""

    # the level statistics the plan was made from, on its grid: the n pixels, or the sparse
    # round's blocks (renderer.sparse_pilot; spread to pixels only where asked: at 1024^2 that
    # took 73 ms for the one array the later stages read, I)
    stats: LevelStats
    plan: Plan  # per pixel (n,)
    levels: int  # L, rate levels the final stage uses
    I: np.ndarray  # (n,) the plan's pixel values (stats.I per pixel; a block's for its pixels)
    pilot_rounds: int = 1  # rounds the adaptive pilot took (more_pilot)
    edges: EdgeMoments | None = None  # the emitter outlines' rays whose floors the plan took


def schedule(samples: SampleSums, pilot: PilotSums, width: int, height: int, job: JobSettings,
             edges: EdgeMoments | None = None,
             classes: np.ndarray | Callable[[], np.ndarray | None] | None = None) -> Schedule:
    """From the merged pilot sums of every pixel (image order) to the per-pixel plan; from the
    sparse round alone (its compact sums, or image order), the plan of its blocks on their
    pixels (renderer.sparse_pilot). edges: the emitter outlines' moments
    (renderer.emitter_edges.edge_moments), floors on the pilot's V_0 and I there. classes: the
    sparse grid's block classes (block_classes), within which a block plan pools V_0, each
    block an emitter's outline crosses keeping the plain V_0 (sparse_pilot.outline_classes);
    or a function returning them (or None), called where level_stats needs them (another thread
    may be computing them meanwhile); None: the plain pooling (a plain pilot ignores them)."""
    if is_sparse(samples, width * height):
        sampled, held = sparse.rows_of(samples, width, height)
        blocks, tree = sparse.to_blocks(samples, pilot, width, height, rgb=False, pixels=sampled, rows=held)
        cols, rows = sparse.grid(width, height)
        owner = sparse.block_of(width, height)
        floors = floors_on(edges, cols * rows, owner)
        if classes is not None:
            classes = _with_outlines(classes, None if edges is None else owner[edges.pixels])
        stats, plan_, L = _plan_grid(blocks, tree, cols, rows, job, floors, classes,
                                     outline_cells(edges, cols * rows, owner))
        return Schedule(stats=stats, plan=sparse.plan_to_pixels(plan_, width, height), levels=L,
                        I=stats.I[owner], pilot_rounds=1, edges=edges)
    stats, plan_, L = _plan_grid(samples, pilot, width, height, job, floors_on(edges, width * height),
                                 outline=outline_cells(edges, width * height))
    rounds = pilot_rounds(pilot_spp_of(samples), job) + int(sparse_first(job, width, height))
    return Schedule(stats=stats, plan=plan_, levels=L, I=stats.I, pilot_rounds=rounds, edges=edges)


def _with_outlines(classes, outline_blocks: np.ndarray | None):
    """schedule's classes with the emitter outlines' blocks of the plain V_0 (outline_blocks:
    their grid ids, None: no outlines), as they came: an array, or a function of none (deferred
    as it was; None from it: no classes)."""
    if outline_blocks is None:
        return classes
    add = lambda c: None if c is None else sparse.outline_classes(c, outline_blocks)  # noqa: E731
    return (lambda: add(classes())) if callable(classes) else add(classes)


def _plan_grid(samples: SampleSums, pilot: PilotSums, width: int, height: int, job: JobSettings,
               floors: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
               classes: np.ndarray | Callable[[], np.ndarray | None] | None = None,
               outline: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[LevelStats, Plan, int]:
    """Level statistics, plan and modelled levels L of a width x height grid's merged pilot;
    floors: (V_0 floor, I floor, their dof) from the emitter outlines (renderer.emitter_edges.floors_on);
    outline: their (quiet, seen) cells (renderer.emitter_edges.outline_cells);
    classes: the grid's cell classes V_0 is pooled within (renderer.pilot.class_pooled_v0)."""
    pixels = np.arange(width * height, dtype=np.int64)
    stats = level_stats(samples, pilot, np.asarray(job.pilot_rates, np.float64), width, height, pixels,
                        job.pooling, classes, outline)
    if floors is not None:
        v, m, nu = floors
        # where the outline's rays set V_0 it rests on their samples (512), not on the pilot's
        # few: the Jensen factor for the pilot's dof (up to 2) doubled N there (the QA sweep's
        # pixel_absolute edges: mean (error / target)^2 0.3-0.6 on the sized pixels)
        dof = None if stats.dof is None else np.where(v > stats.V0, np.maximum(stats.dof, nu), stats.dof)
        stats = replace(stats, V0=np.maximum(stats.V0, v), I=np.maximum(stats.I, m), dof=dof,
                        I_low=None if stats.I_low is None else np.maximum(stats.I_low, m))
    L = choose_levels(stats) if job.model_levels else stats.levels
    stats = stats.lumped(L)
    resized = lambda N: second_round_for(N, job)  # noqa: E731
    return stats, plan(stats, job.tolerance, job.rates, job.budget, resized), L


def wants_classes(samples: SampleSums, width: int, height: int, job: JobSettings) -> bool:
    """Whether a schedule of the merged pilot `samples` pools V_0 by block class: the sparse round
    alone, and JobSettings.class_pooling (block_classes gives None otherwise)."""
    return job.class_pooling and is_sparse(samples, width * height)


def block_classes(scene, samples: SampleSums, width: int, height: int, job: JobSettings) -> np.ndarray | None:
    """The sparse grid's block classes (renderer.sparse_pilot.corner_classes, the sun disc's
    blocks keeping the plain V_0, sun_classes) where the merged pilot `samples` is the sparse round
    alone and the job pools V_0 by class (JobSettings.class_pooling), else None: what
    schedule's `classes` takes, from the scene's geometry, environment and camera alone (the
    farm's scheduling task computes the same bytes)."""
    if not wants_classes(samples, width, height, job):
        return None
    return sparse.sun_classes(scene, sparse.corner_classes(scene, width, height), width, height)


def second_round_for(N: np.ndarray, job: JobSettings) -> bool:
    """Whether a plan of N (n,) camera samples per pixel is rendered in two rounds
    (renderer.reallocate): a job that may take two rounds, and at least verify.min_mean_samples
    per pixel (a function of the pilot alone, so the choice knows nothing of the final samples)."""
    return may_take_two_rounds(job) and N.size > 0 and float(N.mean()) >= job.verify.min_mean_samples


def two_rounds(plan: Plan, job: JobSettings) -> bool:
    """Whether the final stage renders only the first round of the plan (second_round_for)."""
    return second_round_for(plan.N, job)


def final_samples(plan: Plan, job: JobSettings) -> np.ndarray:
    """(n,) int64 camera samples per pixel of the final stage: the plan's N, or its first round."""
    return first_round(plan.N, job.verify.share_for(job.tolerance.mode)) if two_rounds(plan, job) else plan.N


def final_tasks(plan: Plan, width: int, height: int, job: JobSettings) -> list[Task]:
    """Cut the final work (final_samples) into tasks of about job.task_rays predicted rays
    (sum N_p C_p), or into job.min_tasks tasks where that makes them smaller.

    Pixels go in tile order (neighbours share a task: coherent rays, cheap transfers); a task
    closes when its predicted cost reaches the stage's cost over that many tasks, so a tile with
    bright edges is cut into fewer pixels per task; a pixel whose own budget exceeds a task is
    cut into sample ranges.
    """
    N = final_samples(plan, job)
    return cut_tasks(N, np.zeros_like(N), plan, width, height, job)


def topup_tasks(plan: Plan, verdict: Verdict, width: int, height: int, job: JobSettings) -> list[Task]:
    """The verification round's tasks: each pixel's samples first_p .. first_p + extra_p - 1 of
    the final stream, with the plan's rates, cut as the final stage is."""
    return cut_tasks(verdict.extra, verdict.first, plan, width, height, job)


# A piece of the tail split (JobSettings.split_tail) is at least this many predicted rays (~0.1 ms
# on one core, what a task costs of its own): a smaller stage is not split
MIN_TAIL_RAYS = 2000.0


def _split_tail(task_of: np.ndarray, rays, size: float) -> np.ndarray:
    """task_of (m,) int64, the task of each piece in cut order (cut_pieces, ascending), with the
    pieces of the last task (of `size` predicted rays) renumbered into three smaller ones, of
    size / 2, size / 4, size / 4 (JobSettings.split_tail: why). rays(lo): the predicted rays of
    pieces lo.. (only the tail's are needed: the stage's are ~20 times as many)."""
    if task_of.size == 0:
        return task_of
    last = int(task_of[-1])
    lo = int(np.searchsorted(task_of, last))
    r = rays(lo)
    x = (np.cumsum(r) - r) / size  # a piece's start within the last task, in tasks of `size`
    out = task_of.copy()
    out[lo:] = last + (x >= 0.5) + (x >= 0.75)
    return out


def cut_tasks(N: np.ndarray, first: np.ndarray, plan: Plan, width: int, height: int,
              job: JobSettings) -> list[Task]:
    """Tasks rendering samples first_p .. first_p + N_p - 1 of every pixel (N, first (n,) int64)
    at the plan's rates, cut by predicted cost as final_tasks describes."""
    if not N.any():
        return []  # (the top-up of most jobs: its cut took ~0.15 ms of a 21 ms job for nothing)
    order = tile_order(width, height, job.tile)
    N = N[order]
    cost = np.maximum(plan.cost_sample[order], 1.0)
    total = float(np.sum(N * cost))
    size = min(job.task_rays, max(total / job.min_tasks, job.min_task_rays, 1.0))  # rays per task, at most
    # ... evened out over the ceil(total / size) tasks that makes: the last task was a remainder,
    # and a small stage's two tasks one of 40k and one of 10k rays, which left a core idle (the
    # low mountain's top-up at 128^2, relMSE 1e-3: 5.9 ms on two threads, as on one)
    size = max(total / max(np.ceil(total / size), 1.0), 1.0)
    piece_px, start, count, task_of = cut_pieces(np.ascontiguousarray(N, np.int64), cost, float(size))
    if job.split_tail and size / 4 >= MIN_TAIL_RAYS:
        task_of = _split_tail(task_of, lambda lo: count[lo:] * cost[piece_px[lo:]], size)
    tasks = []
    bounds = [0, *(np.flatnonzero(np.diff(task_of)) + 1).tolist(), piece_px.shape[0]]
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b > a:
            px = order[piece_px[a:b]]
            # (rates by take: a fancy index of the (n, L) rows went row by row, ~10x slower)
            tasks.append(Task(px, first[px] + start[a:b], count[a:b], plan.rates.take(px, axis=0), stream=STREAM_FINAL))
    # numbered in the order they are handed out (longest first): results merge in task order,
    # and the local renderer merges each as soon as those before it are (tasks.merge_rendered)
    return [tasks[i] for i in longest_first(tasks, plan.cost_sample)]


def check(final: SampleSums, pilot: SampleSums, plan: Plan, I: np.ndarray, job: JobSettings,
          width: int, height: int) -> Verdict:
    """The verification round's verdict on the merged final sums (image order), the pilot's sums
    (image order, or the sparse round's compact ones) giving the pixel values its weights use:
    the second round's allocation (renderer.reallocate) where the final stage was its first
    round, else the one-round check (renderer.verify).
    plan, I: the schedule's plan and pixel values (Schedule.plan, Schedule.I), all of the
    schedule the round reads (the farm stores them with the plan rather than planning again)."""
    eps = job.budget.relmse_eps if job.tolerance.mode == "image_relmse" else None
    held = sparse.sampled_pixels(width, height) if sparse.is_compact(pilot, width * height) else None
    value = pixel_values(pilot, final, held)
    weight = error_weights(I, plan, job.tolerance, job.budget,
                           value.mean(axis=1) if job.tolerance.mode == "pixel_relative" else None)
    # an image_relmse pixel's relMSE per sample measured across its halves
    # (reallocate.measured_relmse), as both rounds measure it: its variance and its value from
    # the same few samples are correlated (one bright sample raises both), and the own-sample
    # figure read low: at ~6-9 samples a pixel the QA sweep's corridor measured 0.95-1.18 of its
    # prediction where the reference's values gave 1.18-1.54, and the job reached 1.39x its tolerance
    u = None if eps is None else measured_relmse(final, pilot, value, eps, held)
    per_sample = None if u is None else u / np.maximum(final.count, 1)  # what the pixel mean has
    if not two_rounds(plan, job):
        return verify(final, plan, weight, target_figure(job.tolerance), job.budget, job.verify,
                      relmse_eps=eps, value_rgb=value, measured=per_sample)
    first = final_samples(plan, job)
    if job.tolerance.mode == "pixel_absolute":
        v = verify(final, first_round_plan(plan, first), weight, 1.0, job.budget, job.verify,
                   over=plan.N > job.budget.n_min)
        # a round that measured nothing (too few pixels, targets whose square underflows) leaves
        # the plan as it was: the rest of it
        extra = v.extra if np.isfinite(v.factor) else plan.N - first
        return Verdict(first, extra, v.ratio, v.factor, v.pixels)
    if job.tolerance.mode == "pixel_relative":
        extra = resize_pixels(final, first, plan, width, height, job.budget, job.verify.max_factor)
    else:
        extra, _ = reallocate(final, pilot, first, plan, I, value, width, height, job.tolerance.value,
                              job.budget, job.verify.max_factor, held, u)
    # reported as the one-round check does: measured over predicted error of the first round
    # (pixels with >= 2 samples; image_relmse's measured across halves, as the round sized it),
    # and that round's measured figure (relMSE, or mean (error / target)^2) over the target
    ok = (final.count >= 2) & (plan.var_sample > 0)
    meas = measured_terms(final, weight, eps, value) if per_sample is None else per_sample
    pred = weight * first_round_plan(plan, first).var_pixel  # the plan's variance (Jensen factor in) at N1
    P = float(pred[ok].sum())
    ratio = float(meas[ok].sum()) / P if P > 0 else float("nan")
    return Verdict(first, extra, ratio, float(np.mean(meas)) / target_figure(job.tolerance), int(ok.sum()))


@dataclass
class Assembled:
    """The job's outputs as arrays (row 0 = top)."""

    image: np.ndarray  # (H, W, 3) float64 linear RGB
    stderr_predicted: np.ndarray  # (H, W) predicted standard error of the scalar pixel value (predicted_stderr)
    stderr_measured: np.ndarray  # (H, W) from the final samples' own spread
    samples: np.ndarray  # (H, W) int64 camera samples
    rates: np.ndarray  # (H, W, L) the rates used


def predicted_stderr(var_pixel: np.ndarray, N: np.ndarray, count: np.ndarray) -> np.ndarray:
    """(n,) the plan's predicted standard error of each pixel's mean at the `count` camera samples
    it got (a top-up, or the two rounds of renderer.reallocate, move it off the plan's N): its
    predicted variance per sample, var_pixel * N, over count; the plan's own where count is 0."""
    got = np.asarray(count) > 0
    return np.sqrt(np.where(got, var_pixel * N / np.where(got, count, 1), var_pixel))


def predicted_error_map(final: SampleSums, plan: Plan, I: np.ndarray, job: JobSettings, width: int,
                        height: int) -> np.ndarray:
    """(n,) the predicted standard error of each pixel's scalar mean at the samples it got (final
    and top-up merged, image order): the plan's (predicted_stderr), or for a job in two rounds
    (two_rounds) the variance per sample measured in and around it
    (renderer.reallocate.measured_var_sample) over its count. I: the plan's pixel values."""
    if not two_rounds(plan, job):
        return predicted_stderr(plan.var_pixel, plan.N, final.count)
    var = measured_var_sample(final, plan, I, width, height, job.budget.relmse_eps)
    got = final.count > 0
    return np.sqrt(np.where(got, var / np.where(got, final.count, 1), plan.var_pixel))


def assemble(final: SampleSums, sched: Schedule, job: JobSettings, width: int, height: int) -> Assembled:
    """Image and error maps from the merged final sums (image order)."""
    n, plan_ = final.count.shape[0], sched.plan
    image, meas, predicted = np.empty((n, 3)), np.empty(n), np.empty(n)
    f = lambda x, t=np.float64: np.ascontiguousarray(x, t)  # noqa: E731
    # in one pass (accum_kernels.outputs_into: the numpy expressions' bytes; predicted_stderr's
    # where the plan's N was final), the two rounds' measured map apart
    outputs_into(f(final.sum_rgb), f(final.count, np.int64), f(final.m2), f(plan_.var_pixel),
                 f(plan_.N, np.int64), image, meas, predicted)
    if two_rounds(plan_, job):
        predicted = predicted_error_map(final, plan_, sched.I, job, width, height)
    return Assembled(
        image=image.reshape(height, width, 3),
        stderr_predicted=predicted.reshape(height, width),
        stderr_measured=meas.reshape(height, width),
        samples=final.count.reshape(height, width),
        rates=plan_.rates.reshape(height, width, -1),
    )


def summary(sched: Schedule, pilot: SampleSums, final: SampleSums | None, times: dict[str, float],
            verdict: Verdict | None = None) -> dict:
    """JSON-ready numbers of a job: predictions, rays per stage, clamps, time per stage (s)."""
    p, edges = sched.plan, sched.edges
    sparse_round = is_sparse(pilot, p.N.size)
    # hits over the rows holding samples, so that the sparse round's compact sums (the local
    # render's) and its image-order ones (the farm's) add the same numbers in the same order
    held = np.flatnonzero(pilot.count) if sparse_round and not sparse.is_compact(pilot, p.N.size) else None
    out = {
        "tolerance": {"mode": p.mode, "predicted_error": float(p.predicted_error)},
        "levels": int(sched.levels),
        "pilot": {"camera_samples": int(pilot.count.sum()), "rays": int(pilot.rays.sum()),
                  "spp": pilot_spp_of(pilot), "rounds": int(sched.pilot_rounds),
                  # planned on blocks (renderer.sparse_pilot); the clamps count blocks
                  "sparse": sparse_round,
                  "hits": pilot_hits(pilot, held)},
        # the emitter outlines' own camera rays (renderer.emitter_edges), one ray each
        "edges": {"pixels": 0 if edges is None else int(edges.pixels.size),
                  "camera_samples": 0 if edges is None else int(edges.counts().sum())},
        "final_predicted": {"camera_samples": int(p.N.sum()), "rays": float(p.total_rays)},
        "clamps": {"n_at_min": p.n_at_min, "n_at_max": p.n_at_max, "n_reoptimised": p.n_reoptimised,
                   **{k: int(v) for k, v in p.rate_clamps.items()}},
        "rates": {f"r{i + 1}": {"min": float(p.rates[:, i].min()), "median": float(np.median(p.rates[:, i])),
                                "max": float(p.rates[:, i].max())} for i in range(p.rates.shape[1])},
        "times_s": {k: round(float(v), 4) for k, v in times.items()},
    }
    if final is not None:
        out["final"] = {"camera_samples": int(final.count.sum()), "rays": int(final.rays.sum())}
    if verdict is not None:
        out["verify"] = verdict.summary()
    return out
