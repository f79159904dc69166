"""The pilot stage's rounds, as pure functions over arrays: its tasks, the sparse round that may
come first, and whether the merged pilot so far is big enough (renderer.job plans from it).

The pilot sizes itself (`more_pilot`): a rare event (hard case 2: a tiny bright light under pure
path tracing) leaves a pilot of pilot_spp samples with only a handful of nonzero camera samples in
the whole image, too few for any pooling to estimate a variance from. After each pilot round, if
the image-wide hit count (`pilot_hits`) is below job.pilot_hits and the pilot has fewer than
job.max_pilot_spp samples per pixel, one more round doubles it (samples P..2P-1 of every pixel on
the pilot stream, same rates, same tiles, merged after the earlier rounds in task order) and the
decision is made again. It also grows, up to job.cost_pilot_spp, while the final stage is
predicted to cost more than job.pilot_cost_ratio times the pilot (`final_rays_estimate`): a
bigger pilot's better plan pays only where the final stage dwarfs it, and only where the plan's
N is the final word. An image_relmse job in two rounds (renderer.reallocate) allocates its second
half from the final samples, and there the bigger pilot did not pay (Cornell / radiosity box
128^2 at relMSE 1e-3, 8 seeds, relMSE x rays pilot included: 4 samples 0.0220 / 0.0300, 6
samples 0.0224 / 0.0301, 8 samples 0.0229 / 0.0304), nor in a pixel_relative job in two rounds
(renderer.reallocate.resize_pixels sizes each pixel from its neighbours' final samples; time x
mean (error / target)^2 on the sized pixels from the spread of 4-8 interleaved seeds, tolerances
asking ~64 samples in the median pixel, 8 against 4 samples: Cornell 128^2 0.732 / 0.685,
256^2 2.94 / 2.49, 512^2 12.2 / 10.6, radiosity box 128^2 0.891 / 0.858; the one worse, Cornell
64^2 at 0.05, 0.292 / 0.300). So it grows beyond pilot_spp only where N is final: pixel_absolute
and one-round jobs (not `may_take_two_rounds`; there 4 samples cost Cornell 128^2 under
pixel_absolute 6% more time and 19% more rays at the same score). pixel_absolute in two rounds
grows as in one: its second round scales the whole plan by one factor, so the plan's shape is
still the pilot's. An image_relmse job that may
take two rounds instead starts at two_round_start_spp (2) and grows to pilot_spp by the same
rule (`first_pilot_spp`), where a small final stage made the 4-sample pilot a large share of the
job. On an image of at least 64 px a side such a job starts lower still, with the
sparse round (renderer.sparse_pilot: two samples per block of 2 x 2 pixels, or larger blocks on a
large image, planned on the blocks), which `after_sparse` completes to that 2-sample pilot only
where the final stage dwarfs it. Unbiased by construction: the decision looks only at pilot samples, and no
pilot sample ever enters the image; the final samples are independent of it given the plan.
"""
from __future__ import annotations

import functools
from typing import TYPE_CHECKING

import numpy as np

from .accum import SampleSums
from .pooling import kish_hits
from . import sparse_pilot as sparse
from .sparse_pilot import is_sparse
from .tasks import Task, tile_pixels
from .tracer import STREAM_PILOT

if TYPE_CHECKING:  # the settings' module plans from these rounds: no import cycle at run time
    from .job import JobSettings

# the most camera samples per pixel a pilot round may be asked for (a farm job's pilot.spp, the
# CLI's --pilot-spp): 32x the default's largest pilot, and a pilot past that is a final stage
MAX_PILOT_SPP = 4096


def exact_pilot(spp: int) -> dict:
    """JobSettings fields for a pilot whose first round is exactly `spp` samples per pixel: no
    smaller two-round start (two_round_start_spp) and no sparse round before it. What an
    explicit pilot size means (the API's pilot.spp, the CLI's --pilot-spp, a bench's "k-sample
    pilot"); the cost and hit rules may still grow it."""
    return {"pilot_spp": spp, "two_round_start_spp": spp, "sparse_pilot": False}


def pilot_tasks(width: int, height: int, job: JobSettings, first: int = 0,
                count: int | None = None) -> list[Task]:
    """Tiles of samples first .. first + count - 1 of every pixel with the pilot rates,
    collecting the per-level statistics; by default the first round: 0 .. first_pilot_spp - 1,
    or the sparse round (sparse_first: sample 0 of two pixels per block, sparse_pilot.sampled_pixels)."""
    n = width * height
    if count is None and first == 0 and sparse_first(job, width, height):
        return [Task(*arrays, stream=STREAM_PILOT, pilot=True) for arrays in
                _sparse_round(width, height, tuple(float(m) for m in job.pilot_rates),
                              _sparse_tile(width, height, job))]
    count = first_pilot_spp(job) if count is None else count
    return pilot_runs(np.full(n, first, np.int64), np.full(n, count, np.int64), width, height, job)


@functools.lru_cache(maxsize=8)
def _sparse_round(width: int, height: int, rates: tuple[float, ...], tile: int) -> tuple[tuple, ...]:
    """The sparse round's tasks as (pixels, start, count, rates) arrays, read-only: sample 0 of
    the sampled pixels (sparse_pilot.sampled_pixels) in tiles of tile pixels a side, tiles of b x b
    job tiles (b pixels a block) so that a task holds as many camera samples as a 2-sample
    pilot's tile (in job.tile tiles the low mountain's sparse round at 128^2 was 16 tasks of 512
    samples and took 9.0 ms, in 4 tasks 6.5 ms). A function of the image and the pilot settings
    alone: made once (0.16 ms of a 22 ms job at 128^2), each job its own Task objects."""
    n = width * height
    every = np.zeros(n, np.int64)
    every[sparse.sampled_pixels(width, height)] = 1
    out = []
    for t in _runs(np.zeros(n, np.int64), every, width, height, np.asarray(rates, np.float64), tile):
        for a in t:
            a.flags.writeable = False
        out.append(t)
    return tuple(out)


def pilot_runs(start: np.ndarray, count: np.ndarray, width: int, height: int, job: JobSettings,
               tile: int | None = None) -> list[Task]:
    """Pilot tiles (tile x tile pixels, default job.tile) of samples start_p .. start_p +
    count_p - 1 of each pixel (start, count (width * height,) int64), pixels with count 0 left
    out (a tile with none: no task)."""
    return [Task(*arrays, stream=STREAM_PILOT, pilot=True) for arrays in
            _runs(start, count, width, height, np.asarray(job.pilot_rates, np.float64), tile or job.tile)]


def _runs(start: np.ndarray, count: np.ndarray, width: int, height: int, m: np.ndarray,
          tile: int) -> list[tuple]:
    """pilot_runs' tasks as (pixels, start, count, rates (n, L) = m) arrays."""
    out = []
    for px in tile_pixels(width, height, tile):
        px = px[count[px] > 0]
        if px.size:
            out.append((px, start[px], count[px], np.tile(m, (px.size, 1))))
    return out


def sparse_first(job: JobSettings, width: int, height: int) -> bool:
    """Whether the job's pilot starts with the sparse round (renderer.sparse_pilot): an
    image_relmse job that may take two rounds (small_first_pilot), on a large enough image."""
    return job.sparse_pilot and small_first_pilot(job) and sparse.applies(width, height)


def sparse_round_tasks(width: int, height: int, job: JobSettings) -> int:
    """How many tasks the sparse round has (pilot_tasks: one per tile of block_size x job.tile
    pixels a side, each holding sampled pixels), 0 where the job's pilot does not start with it:
    pilot results p0 .. p<that - 1> alone are that round (the farm merges them compactly)."""
    if not sparse_first(job, width, height):
        return 0
    side = _sparse_tile(width, height, job)
    return -(-width // side) * -(-height // side)


def _sparse_tile(width: int, height: int, job: JobSettings) -> int:
    """Pixels a side of the sparse round's tiles: job.tile blocks, so that a task holds as many
    camera samples as a 2-sample pilot's tile."""
    return sparse.block_size(width, height) * job.tile


def pilot_hits(samples: SampleSums, pixels: np.ndarray | None = None) -> float:
    """Image-wide hits of the merged pilot: the sum over pixels of the Kish count of nonzero
    camera samples (renderer.pooling.kish_hits), what the pooled moments rest on. pixels: the
    only ones holding samples, if known (the sparse round's, renderer.sparse_pilot.sampled_pixels)."""
    return float(kish_hits(samples, pixels).sum())


def pilot_spp_of(samples: SampleSums) -> int:
    """Pilot camera samples per pixel of the merged pilot (every pixel has the same, but for
    the sparse round's: 1)."""
    return int(samples.count.max(initial=0))


def first_pilot_spp(job: JobSettings) -> int:
    """Camera samples per pixel of the pilot's first round: pilot_spp, or for a job that may take
    two rounds min(two_round_start_spp, pilot_spp), which the cost rule grows to pilot_spp."""
    return min(job.two_round_start_spp, job.pilot_spp) if small_first_pilot(job) else job.pilot_spp


def pilot_rounds(spp: int, job: JobSettings) -> int:
    """How many rounds a pilot of `spp` samples per pixel took: first_pilot_spp, then doublings
    up to max_pilot_spp."""
    rounds, p = 1, first_pilot_spp(job)
    while p < spp:
        p, rounds = min(2 * p, job.max_pilot_spp), rounds + 1
    return rounds


def final_rays_estimate(samples: SampleSums, job: JobSettings) -> float:
    """Rays the final stage will take, roughly, from the merged pilot's own camera samples (image
    order) without a plan: each pixel's sample variance, value and rays per sample at the pilot's
    rates, N sized for the tolerance (image_relmse by its Lagrange closed form), at least n_min.
    Only decides whether a bigger pilot pays (more_pilot), so a factor of ~2 does not matter; it
    costs a few numpy passes, not a scheduling step."""
    count = samples.count.astype(np.float64)
    ok = count >= 2
    var = np.where(ok, samples.m2 / np.maximum(count - 1.0, 1.0), 0.0)
    c = np.where(count > 0, samples.rays / np.maximum(count, 1.0), 0.0)
    tol, budget = job.tolerance, job.budget
    if tol.mode == "image_relmse":
        w = var / (samples.mean ** 2 + budget.relmse_eps)
        with np.errstate(over="ignore"):  # a tolerance near the underflow: N inf, a pilot that grows
            N = np.sqrt(w / np.maximum(c, 1.0)) * np.sum(np.sqrt(w * c)) / (max(ok.size, 1) * tol.value)
    else:
        scale = np.maximum(samples.mean, budget.relative_floor) if tol.mode == "pixel_relative" else 1.0
        # floored like plan's tau: a tolerance whose square underflows asks for n_max, not 1/0
        with np.errstate(over="ignore"):  # clipped to n_max below
            N = var / np.maximum((tol.value * np.asarray(scale, np.float64)) ** 2, np.finfo(float).tiny)
    return float(np.sum(np.clip(N, budget.n_min, budget.n_max) * c))


def more_pilot(samples: SampleSums, width: int, height: int, job: JobSettings, lit: bool = True) -> list[Task]:
    """The next pilot round's tasks, or [] if the merged pilot so far (samples, image order) is
    big enough. It grows while it has fewer than job.pilot_hits hits (pilot_hits), up to
    job.max_pilot_spp samples per pixel; and while the final stage is predicted to cost more than
    job.pilot_cost_ratio times it (final_rays_estimate), up to job.cost_pilot_spp where the
    plan's N is the final word, or up to job.pilot_spp for a job that may take two rounds (it
    started at first_pilot_spp; a plan that ends up below verify.min_mean_samples is one round
    too, which the pilot cannot know yet). The round renders samples P .. min(2P, cap) - 1 of
    every pixel, P the pilot's size and cap the limit of the rule that asked for it
    (max_pilot_spp for hits, else the cost rule's). After the sparse round (sparse_first) the next
    round completes it to first_pilot_spp samples in every pixel, if it is needed (after_sparse).
    lit: whether anything in the scene emits (CompiledScene.emits); where nothing does no round
    can find a hit, and a closed white room at max_depth 1024 spent 8 s of its 128^2 pilot growing
    to 128 samples a pixel for a black image (session 35)."""
    if is_sparse(samples, width * height):
        return after_sparse(samples, width, height, job, lit)
    spp = pilot_spp_of(samples)
    if spp >= job.max_pilot_spp:
        return []
    few_hits = lit and pilot_hits(samples) < job.pilot_hits
    # (pixel_absolute's second round scales the plan it has: its pilot grows as in one round)
    small = may_take_two_rounds(job) and job.tolerance.mode != "pixel_absolute"
    cost_cap = job.pilot_spp if small else job.cost_pilot_spp
    pays = (spp < cost_cap
            and final_rays_estimate(samples, job) > job.pilot_cost_ratio * float(samples.rays.sum()))
    if not (few_hits or pays):
        return []
    to = min(2 * spp, job.max_pilot_spp if few_hits else cost_cap)
    return pilot_tasks(width, height, job, spp, to - spp)


def after_sparse(samples: SampleSums, width: int, height: int, job: JobSettings, lit: bool = True) -> list[Task]:
    """After the sparse round (samples: its merged sums, compact or image order,
    sparse_pilot.rows_of): [] if its block plan will do, else the tasks completing it to
    first_pilot_spp samples in every pixel (samples count_p .. of each pixel). Completed where
    it has fewer than job.pilot_hits hits, as any pilot grows, or where the final stage is
    predicted to cost more than job.sparse_cost_ratio times the plain pilot would
    (final_rays_estimate on the blocks, times pixels per block; the plain pilot's rays from the
    sparse round's rays per sample)."""
    n = width * height
    sampled, rows = sparse.rows_of(samples, width, height)
    blocks, _ = sparse.to_blocks(samples, None, width, height, rgb=False, pixels=sampled, rows=rows)
    final = final_rays_estimate(blocks, job) * n / max(blocks.count.size, 1)
    # the plain pilot's rays, from the sparse round's rays per camera sample
    per_sample = float(samples.rays.sum()) / max(int(samples.count.sum()), 1)
    plain = per_sample * first_pilot_spp(job) * n
    if (not lit or pilot_hits(samples, rows) >= job.pilot_hits) and final <= job.sparse_cost_ratio * plain:
        return []
    count = np.zeros(n, np.int64)
    count[sampled] = samples.count[rows]
    return pilot_runs(count, np.maximum(first_pilot_spp(job) - count, 0), width, height, job)


def may_take_two_rounds(job: JobSettings) -> bool:
    """Whether the job's final stage may be two rounds (two_rounds, given a plan): image_relmse,
    pixel_relative where verify.relative_rounds, pixel_absolute where verify.absolute_rounds,
    with the round on and a first-round share below 1. Where not, the plan's N is what the final
    stage renders."""
    v = job.verify
    mode = job.tolerance.mode
    rule = {"image_relmse": True, "pixel_relative": v.relative_rounds, "pixel_absolute": v.absolute_rounds}
    return v.enabled and v.share_for(mode) < 1.0 and rule[mode]


def small_first_pilot(job: JobSettings) -> bool:
    """Whether the pilot starts at two_round_start_spp and grows by the cost rule only up to
    pilot_spp: an image_relmse job that may take two rounds (module docstring). A pixel_relative
    job keeps the one-round pilot even in two rounds: its second round sizes each pixel from its
    neighbours, and a 2-sample pilot that misses a pixel's variance leaves the first round too
    small to show it (tried: the radiosity box under pixel_absolute, one seed of four 100x the
    target in (error / target)^2)."""
    return may_take_two_rounds(job) and job.tolerance.mode == "image_relmse"
