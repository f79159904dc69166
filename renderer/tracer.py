"""The wavefront path tracer: per-pixel camera samples and per-level rates, whole levels per batch.

A task names pixels and, per pixel, a range of camera sample indices and the rates r_1..r_L of the
rate levels. Camera samples are traced in chunks; within a chunk all rays of a level go to Embree
in one call and are shaded by numba kernels (`shade_kernels`), children are spawned by stochastic
rounding of the rate (splitting for r >= 1, Russian roulette for r < 1). Each camera sample's
estimate F is summed on the way down (every ray's value times the 1/r weights of its ancestors);
only pilot tasks keep the levels and fold the tree back up (`tree_kernels`) for their statistics.
Ray buffers are allocated per task and reused by every level of every chunk. A task's chunks, each
chunk's whole level loop, run in one numba call (`wavefront_kernels`: why) on the backends numba can
call (Embree's packets, the brute force); `_trace_chunk` below is the same loop in Python, for
embreex and for timing the ray queries from outside (bench/tracer_speed.py), kept byte-identical by
a test.
Beyond the rate levels the tracer uses rate 1 and, from intersection `rr_depth` on, Mitsuba's
throughput roulette (q = min(max_rgb(T) / prod(q so far), 0.95)); with no rate levels at all this
is the uniform path tracer every speed claim is compared against.

Pilot tasks also return the per-intersection statistics of method.md (g) (`PilotSums`).
"""
from __future__ import annotations

import threading
import weakref
from dataclasses import dataclass

import numpy as np

from .accel import Accel, get_accel
from .accum import PilotSums, SampleSums
from .allocator import keep_large_buffers
from .chunk_kernels import chunk_pieces, expected_breadth
from .camera import camera_rays
from .compiled import ENV_SKY, CompiledScene
from .shade_kernels import MAX_CHILDREN, apply_shadows, level_kernel
from .wavefront_kernels import render_chunks
from .tree_kernels import (accumulate_samples, combine_level, count_per_slot, count_shadow_rays, pilot_level,
                           reduce_children, strata_pairs)

STREAM_FINAL = 0  # random stream of final samples
STREAM_PILOT = 1  # pilot samples are independent of final ones with the same indices
# Expected rays per level per chunk: big enough to hide the per-call costs (~50 us a chunk against
# ~4 ms of tracing), small enough that a level's ray state (~8 MB) stays near the caches. The
# Cornell box's final tasks at 1024^2 (brute force; interleaved, medians of 3-5): 2.8-3.06 s at
# 2^15-2^16 against 3.0-3.23 s at 2^17-2^19; the low mountain's at 512^2 (Embree) alike within
# the noise. Chunks do not change a sample's value nor the order it is summed in (tested).
CHUNK_RAYS = 1 << 16


@dataclass(frozen=True)
class TraceSettings:
    max_depth: int = 8  # Mitsuba semantics: path segments counting the camera ray (8 = up to 7 bounces)
    rr_depth: int = 5  # first intersection where the classic roulette may act (beyond the rate levels)
    nee: bool = True  # next-event estimation with MIS (power heuristic); False = pure path tracing
    # the first intersection's split children's directions in strata, one per cell
    # (renderer.strata). Pilot tasks keep independent children, whose sibling pairs measure
    # what the strata remove (renderer.variance.strata_reduction). False is for tests and
    # studies: a plan's prediction credits the strata, so its rates rendered without them
    # have more variance than it predicts
    split_strata: bool = True
    chunk_rays: int = CHUNK_RAYS


@dataclass
class TaskResult:
    sums: SampleSums  # per pixel of the task, in the task's pixel order
    pilot: PilotSums | None  # per pixel and level, pilot tasks only


def _scene_tables(scene: CompiledScene):
    """_geo_env of the scene, built once per scene object (every task of a job asks again)."""
    with _tables_lock:
        hit = _tables.get(id(scene))
        if hit is not None and hit[0]() is scene:
            return hit[1]
    tables = _geo_env(scene)
    with _tables_lock:
        _tables[id(scene)] = (weakref.ref(scene), tables)
        while len(_tables) > TABLES_KEPT:
            _tables.pop(next(iter(_tables)))
    return tables


TABLES_KEPT = 4  # scenes whose kernel tables a process keeps (as renderer.accel keeps BVHs)
_tables: dict[int, tuple] = {}
_tables_lock = threading.Lock()


def _take_buffers():
    """A (parents, children, scratch) set of ray buffers: one a finished task gave back, or new.
    Reused across the tasks of a process as across the levels and chunks of one task (every row
    a kernel reads it wrote first), which saves each task regrowing them from nothing."""
    with _spare_lock:
        if _spare:
            return _spare.pop()
    return _RaySet(), _RaySet(), _LevelScratch()


def _give_back(bufs) -> None:
    with _spare_lock:
        if len(_spare) < SPARE_KEPT:
            _spare.append(bufs)


SPARE_KEPT = 4  # buffer sets kept for later tasks: one per rendering thread
_spare: list = []
_spare_lock = threading.Lock()


def _geo_env(scene: CompiledScene):
    has_area = scene.emit_tri.shape[0] > 0
    has_sun = scene.has_sun
    p_area = (0.5 if has_sun else 1.0) if has_area else 0.0
    p_sun = (1.0 - p_area) if has_sun else 0.0
    et = scene.emit_tri
    em = scene.material[et]
    offset = ray_offsets(scene.v0, scene.e1, scene.e2)
    emitters = np.ascontiguousarray(np.concatenate(
        [scene.v0[et], scene.e1[et], scene.e2[et], scene.normal[et], scene.emission[em],
         scene.two_sided[em, None], offset[et, None]], axis=1), np.float64)
    geo = (scene.normal, scene.material, scene.albedo, scene.emission, scene.two_sided, scene.v0,
           scene.emit_cdf, emitters, offset)
    env = (int(scene.env_kind), scene.env_color, scene.sky_zenith, scene.sky_horizon, scene.sky_ground,
           scene.sun_dir, scene.sun_radiance if scene.env_kind == ENV_SKY else np.zeros(3),
           float(scene.sun_cos_half), float(max(scene.emit_area, 1e-300)), p_area, p_sun)
    return geo, env


# Rays leave a surface this far along its normal, relative to the triangle's own size and distance
# from the origin (its float32 coordinates are that precise, to ~6e-8): so a point's offset does
# not depend on geometry elsewhere. It was 1e-5 of the whole scene's diagonal, and an unseen
# 1e5-unit quad behind the camera then darkened the Cornell box by half (its bounces left the
# walls 1.7 units out).
OFFSET_REL = 1e-5


def ray_offsets(v0: np.ndarray, e1: np.ndarray, e2: np.ndarray) -> np.ndarray:
    """(T,3) float64 corner and edges -> (T,) offset, world units: OFFSET_REL times the larger of
    the triangle's longest edge and its farthest coordinate from the origin."""
    corners = np.stack([v0, v0 + e1, v0 + e2])
    edges = np.stack([e1, e2, e2 - e1])
    size = np.maximum(np.abs(corners).max(axis=(0, 2)), np.linalg.norm(edges, axis=2).max(axis=0))
    return OFFSET_REL * size


def _chunks(sample_count: np.ndarray, breadth: np.ndarray, chunk_rays: int):
    """Cut the task's camera samples (pixel-major) into chunks of about chunk_rays expected rays.

    Yields per chunk its runs of samples: (slots (P,) int32, first sample offset within the
    pixel's range (P,) int64, samples in the run (P,) int64); a pixel whose samples alone exceed
    a chunk is cut into runs. Runs, not samples: the camera kernel expands them. A pixel's
    samples go in pieces of floor(chunk_rays / max(breadth, 1)) (at least 1), and a chunk closes
    where the pieces' running cost (samples x max(breadth, 1)) crosses a multiple of chunk_rays
    (renderer.chunk_kernels.chunk_pieces).
    """
    slot, first, count, start = chunk_pieces(np.ascontiguousarray(sample_count, np.int64),
                                             np.ascontiguousarray(breadth, np.float64), int(chunk_rays))
    for a, b in zip(start[:-1], start[1:]):
        yield slot[a:b], first[a:b], count[a:b]


def render_task(scene: CompiledScene, pixels: np.ndarray, sample_start: np.ndarray,
                sample_count: np.ndarray, rates: np.ndarray | None, seed: int,
                stream: int = STREAM_FINAL, settings: TraceSettings = TraceSettings(),
                pilot: bool = False, accel: Accel | None = None) -> TaskResult:
    """Render camera samples [sample_start, sample_start + sample_count) of each pixel.

    pixels (n,) int64 flat ids row * width + col; sample_start, sample_count (n,) int64;
    rates (n, L) float64 rates of intersections 1..L (None or L = 0: uniform path tracing);
    pilot: also collect the per-level statistics of method.md (g) (then rates are the pilot's
    m_i, integers >= 2 for the levels to be estimated).
    """
    pixels = np.ascontiguousarray(pixels, np.int64)
    n = pixels.shape[0]
    sample_start = np.ascontiguousarray(sample_start, np.int64)
    sample_count = np.ascontiguousarray(sample_count, np.int64)
    if rates is None:
        rates = np.ones((n, 0))
    rates = np.ascontiguousarray(rates, np.float64)
    if rates.shape[0] != n or sample_start.shape != (n,) or sample_count.shape != (n,):
        raise ValueError("pixels, sample_start, sample_count and rates must have the same length")
    if not np.all(np.isfinite(rates)) or np.any(rates < 0):
        raise ValueError("rates must be finite and >= 0")
    keep_large_buffers()
    accel = accel or get_accel(scene)
    L = rates.shape[1]
    sums = SampleSums.zeros(n)
    psums = PilotSums.zeros(n, L) if pilot else None
    geo, env = _scene_tables(scene)
    bufs = _take_buffers()
    fused = accel.kernel_handle()
    try:
        if fused is not None:
            _render_task_fused(scene, fused, geo, env, pixels, sample_start, sample_count, rates, seed, stream,
                               settings, sums, psums, bufs)
        else:
            for slots, first, count in _chunks(sample_count, expected_breadth(rates), settings.chunk_rays):
                runs = (pixels[slots], sample_start[slots] + first, count)
                _trace_chunk(scene, accel, geo, env, runs, np.repeat(slots, count), rates, seed, stream, settings,
                             sums, psums, bufs)
    finally:
        _give_back(bufs)
    return TaskResult(sums=sums, pilot=psums)


# the pilot statistics' arrays where a task collects none (the kernel's argument types are fixed)
_NO_PILOT = (np.zeros((0, 1)), np.zeros((0, 1)), np.zeros((0, 1), np.int64), np.zeros((0, 1), np.int64),
             np.zeros((0, 1), np.int64), np.zeros((0, 1)))


def _render_task_fused(scene, fused, geo, env, pixels, sample_start, sample_count, rates, seed, stream, settings,
                       sums: SampleSums, psums: PilotSums | None, bufs) -> None:
    """The task's chunks, each as _trace_chunk, in one numba call (wavefront_kernels.render_chunks:
    why); the ray sets it regrows are handed back to bufs."""
    cur, nxt, sc = bufs
    cam = scene.camera
    cam_args = (np.asarray(cam.position, np.float64), np.asarray(cam.forward, np.float64),
                np.asarray(cam.right, np.float64), np.asarray(cam.up, np.float64), float(cam.tan_half_h),
                float(cam.tan_half_v), int(cam.width), int(cam.height))
    a, b, s = render_chunks(fused[0], fused[1], fused[2], cam_args, np.uint64(seed), np.uint64(stream),
                            pixels, sample_start, sample_count, int(settings.chunk_rays),
                            cur.arrays(), nxt.arrays(), sc.arrays(), rates, settings.max_depth, settings.rr_depth,
                            settings.nee, settings.split_strata, geo, env,
                            (sums.sum_rgb, sums.sum2_rgb, sums.count, sums.mean, sums.m2, sums.rays,
                             sums.odd_sum_rgb, sums.odd_sum2_rgb, sums.odd_count),
                            psums is not None, _NO_PILOT if psums is None else
                            (psums.s2_sum, psums.h_sum, psums.n_int, psums.n_par, psums.rays, psums.pair_sum))
    cur.adopt(a)
    nxt.adopt(b)
    sc.adopt(s)


def _regrow(obj, fields, cap: int, keep: int) -> None:
    """Give obj a new (cap, width) or (cap,) array for each (name, width, dtype) of fields,
    holding the first `keep` rows of the old one."""
    for name, width, dtype in fields:
        new = np.empty((cap, width) if width else cap, dtype)
        if keep:
            new[:keep] = getattr(obj, name)[:keep]
        setattr(obj, name, new)


class _RaySet:
    """Buffers of one level's rays (first n rows valid), grown on demand and reused: the tracer
    ping-pongs two sets (parents, children) across levels and chunks instead of allocating new
    arrays per level. Shapes (cap, 3) or (cap,); dtypes as the kernels expect."""

    _FIELDS = (("org", 3, np.float32), ("dir", 3, np.float32), ("key", 0, np.uint64), ("thr", 3, np.float64),
               ("w_rr", 0, np.float64), ("wt", 0, np.float64), ("pdf", 0, np.float64), ("root", 0, np.int32),
               ("parent", 0, np.int32), ("e", 3, np.float64))

    def __init__(self) -> None:
        self.cap = -1
        self.ensure(0)

    def ensure(self, n: int, keep: int = 0) -> None:
        """Capacity for n rays, keeping the first `keep` rows (the rest is garbage: a set is
        fully rewritten before it is read)."""
        if n <= self.cap:
            return
        self.cap = max(n, int(1.5 * self.cap))
        _regrow(self, self._FIELDS, self.cap, keep)

    def arrays(self) -> tuple:
        """The fields in _FIELDS order (renderer.wavefront_kernels' ray set)."""
        return tuple(getattr(self, name) for name, _, _ in self._FIELDS)

    def adopt(self, arrays: tuple) -> None:
        """Take back the fields a kernel may have regrown (all of one capacity)."""
        for (name, _, _), arr in zip(self._FIELDS, arrays):
            setattr(self, name, arr)
        self.cap = arrays[2].shape[0]


class _LevelScratch:
    """Per-parent decisions of one level (K, r: pilot tasks) and the packed shadow rays (as many
    rows as the children's set plus the parents: one per child, one per roulette vertex)."""

    _SHADOW = (("sh_o", 3, np.float32), ("sh_d", 3, np.float32), ("sh_t", 0, np.float32),
               ("sh_owner", 0, np.int32), ("sh_val", 3, np.float64))

    def __init__(self) -> None:
        self.cap = self.sh_cap = -1
        self.ensure(0, 0)

    def ensure(self, n: int, n_children: int, keep: int = 0) -> None:
        """Capacity for n parents and n_children shadow rays, keeping the first `keep` of these."""
        if n > self.cap:
            self.cap = max(n, int(1.5 * self.cap))
            self.K = np.empty(self.cap, np.int32)
            self.r = np.empty(self.cap)
        if n_children > self.sh_cap:
            self.sh_cap = n_children
            _regrow(self, self._SHADOW, n_children, keep)

    def arrays(self) -> tuple:
        """(K, r, then _SHADOW's fields): renderer.wavefront_kernels' scratch."""
        return (self.K, self.r) + tuple(getattr(self, name) for name, _, _ in self._SHADOW)

    def adopt(self, arrays: tuple) -> None:
        self.K, self.r = arrays[0], arrays[1]
        for (name, _, _), arr in zip(self._SHADOW, arrays[2:]):
            setattr(self, name, arr)
        self.cap, self.sh_cap = self.K.shape[0], self.sh_owner.shape[0]


def _trace_chunk(scene, accel, geo, env, runs, slot_of_root, rates, seed, stream,
                 settings, sums: SampleSums, psums: PilotSums | None, bufs) -> None:
    """Trace one chunk: runs = (pixel, first sample index, samples) (P,) int64 each, slot_of_root
    (S,) int32 the slot of each of its S camera samples."""
    S = slot_of_root.shape[0]
    L = rates.shape[1]
    cur, nxt, sc = bufs
    cur.ensure(S)
    camera_rays(scene.camera, seed, stream, runs[0], runs[1], (cur.org, cur.dir, cur.key), counts=runs[2])
    cur.thr[:S] = 1.0
    cur.w_rr[:S] = 1.0
    cur.wt[:S] = 1.0
    cur.pdf[:S] = 0.0
    cur.root[:S] = np.arange(S, dtype=np.int32)
    keep_e = psums is not None  # per-ray values and parents, for the pilot's backward pass
    if keep_e:
        cur.parent[:S] = -1
        cur.e[:S] = 0.0
    f_est = np.zeros((S, 3))  # the camera samples' estimates F, summed level by level
    rays_of_root = np.ones(S, np.int64)
    if psums is not None:
        count_per_slot(cur.root[:S], slot_of_root, psums.rays, 0, 1)
    levels = []  # pilot only, per level: (parent, e, K, r, root, key) for the backward pass
    n = S
    level = 0
    state = np.zeros(3, np.int64)  # level_kernel's progress: (parent, children, shadow rays)
    while True:
        prim = accel.intersect(cur.org[:n], cur.dir[:n])
        nxt.ensure(n)  # enough unless rates split: then the loop below grows it (rarely: sets are reused)
        sc.ensure(n, nxt.cap + n)  # shadow rays: one per child and one per roulette vertex at most
        state[:] = 0
        while not level_kernel(level, n, cur.org, cur.dir, prim, cur.thr, cur.w_rr, cur.wt, cur.pdf, cur.root,
                               cur.key, keep_e, cur.e, f_est, slot_of_root, rates, L, settings.max_depth,
                               settings.rr_depth, settings.nee,
                               settings.split_strata and not keep_e, geo, env, sc.K, sc.r,
                               nxt.org, nxt.dir, nxt.key, nxt.thr, nxt.w_rr, nxt.wt, nxt.pdf, nxt.root,
                               nxt.parent, nxt.e, sc.sh_o, sc.sh_d, sc.sh_t, sc.sh_owner, sc.sh_val,
                               rays_of_root, state):
            nxt.ensure(int(1.5 * nxt.cap) + MAX_CHILDREN, keep=int(state[1]))
            sc.ensure(n, nxt.cap + n, keep=int(state[2]))
        M, n_sh = int(state[1]), int(state[2])
        if n_sh:  # before the parents' e is kept: a roulette vertex's own NEE lands in it
            occl = accel.occluded(sc.sh_o[:n_sh], sc.sh_d[:n_sh], sc.sh_t[:n_sh])
            apply_shadows(n_sh, occl, sc.sh_owner, sc.sh_val, nxt.wt, nxt.root, cur.wt, cur.root, f_est,
                          keep_e, nxt.e, cur.e)
        if psums is not None:
            # keys only for the level-1 rays, whose sibling pairs strata_pairs reads
            levels.append((cur.parent[:n].copy(), cur.e[:n].copy(), sc.K[:n].copy(), sc.r[:n].copy(),
                           cur.root[:n].copy(), cur.key[:n if level == 1 else 0].copy()))
            if level + 1 <= L:
                count_per_slot(cur.root[:n], slot_of_root, psums.n_par, level + 1, 1)
            count_per_slot(nxt.root[:M], slot_of_root, psums.rays, min(level + 1, L), 1)
            if n_sh:
                count_shadow_rays(n_sh, sc.sh_owner, nxt.root, cur.root, slot_of_root, psums.rays, min(level + 1, L))
        if M == 0:
            break
        level += 1
        cur, nxt = nxt, cur
        n = M
    if psums is not None:
        _pilot_backward(levels, slot_of_root, L, psums)
    # each camera sample's index in its pixel: run r holds samples first_r .. first_r + count_r - 1
    head = np.repeat(np.cumsum(runs[2]) - runs[2], runs[2])
    index = np.repeat(runs[1], runs[2]) + (np.arange(S) - head)
    accumulate_samples(f_est, slot_of_root, rays_of_root, (index & 1).astype(np.bool_), sums.sum_rgb,
                       sums.sum2_rgb, sums.count, sums.mean, sums.m2, sums.rays, sums.odd_sum_rgb,
                       sums.odd_sum2_rgb, sums.odd_count)


def _pilot_backward(levels, slot_of_root, L: int, psums: PilotSums) -> None:
    """Fold the ray tree up from the deepest level (Z = e + csum / r) to get the per-intersection
    statistics of method.md (g), and the first intersections' sibling pairs' (renderer.strata);
    the estimates F themselves were summed on the way down."""
    z = levels[-1][1]
    for lev in range(len(levels) - 1, 0, -1):
        par_parent, par_e, par_K, par_r, par_root, _ = levels[lev - 1]
        csum, s1, s2 = reduce_children(levels[lev][0], z, par_e.shape[0])
        if lev <= L:
            pilot_level(lev, par_K, s1, s2, par_root, slot_of_root, psums.s2_sum, psums.h_sum, psums.n_int)
        if lev == 1 and L >= 1:
            strata_pairs(levels[1][0], levels[1][5], z, par_K, par_root, slot_of_root, psums.pair_sum)
        z = combine_level(par_e, par_K, par_r, csum)
