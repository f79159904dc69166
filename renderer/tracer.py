"""The wavefront path tracer: per-pixel camera samples and per-level rates, whole levels per batch.

A task names pixels and, per pixel, a range of camera sample indices and the rates r_1..r_L of the
rate levels. Camera samples are traced in chunks; within a chunk all rays of a level go to Embree
in one call and are shaded by numba kernels (`shade_kernels`), children are spawned by stochastic
rounding of the rate (splitting for r >= 1, Russian roulette for r < 1), and when no ray is left
the tree is folded back up (`tree_kernels`) into each camera sample's estimate F. Beyond the rate
levels the tracer uses rate 1 and, from intersection `rr_depth` on, Mitsuba's throughput roulette
(q = min(max_rgb(T) / prod(q so far), 0.95)); with no rate levels at all this is the uniform path
tracer every speed claim is compared against.

Pilot tasks also return the per-intersection statistics of method.md (g) (`PilotSums`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .accel import Accel, get_accel
from .accum import PilotSums, SampleSums
from .allocator import keep_large_buffers
from .camera import camera_rays
from .compiled import ENV_SKY, CompiledScene
from .shade_kernels import shade_kernel, spawn_kernel
from .tree_kernels import accumulate_samples, combine_level, count_per_slot, pilot_level, reduce_children

STREAM_FINAL = 0  # random stream of final samples
STREAM_PILOT = 1  # pilot samples are independent of final ones with the same indices
CHUNK_RAYS = 1 << 19  # expected rays per level per chunk: big enough to hide per-call costs,
#                        small enough (~60 MB of ray state) to stay in memory on every worker


@dataclass(frozen=True)
class TraceSettings:
    max_depth: int = 8  # Mitsuba semantics: path segments counting the camera ray (8 = up to 7 bounces)
    rr_depth: int = 5  # first intersection where the classic roulette may act (beyond the rate levels)
    nee: bool = True  # next-event estimation with MIS (power heuristic); False = pure path tracing
    chunk_rays: int = CHUNK_RAYS


@dataclass
class TaskResult:
    sums: SampleSums  # per pixel of the task, in the task's pixel order
    pilot: PilotSums | None  # per pixel and level, pilot tasks only


def _geo_env(scene: CompiledScene):
    has_area = scene.emit_tri.shape[0] > 0
    has_sun = scene.has_sun
    p_area = (0.5 if has_sun else 1.0) if has_area else 0.0
    p_sun = (1.0 - p_area) if has_sun else 0.0
    geo = (scene.normal, scene.material, scene.albedo, scene.emission, scene.two_sided,
           scene.emit_tri, scene.emit_cdf, scene.v0, scene.e1, scene.e2)
    env = (int(scene.env_kind), scene.env_color, scene.sky_zenith, scene.sky_horizon, scene.sky_ground,
           scene.sun_dir, scene.sun_radiance if scene.env_kind == ENV_SKY else np.zeros(3),
           float(scene.sun_cos_half), float(max(scene.emit_area, 1e-300)), p_area, p_sun)
    return geo, env


def _chunks(sample_count: np.ndarray, breadth: np.ndarray, chunk_rays: int):
    """Cut the task's camera samples (pixel-major) into chunks of about chunk_rays expected rays.

    Yields (slots (S,) int32, sample offsets within the pixel's range (S,) int64) per chunk; a
    pixel whose samples alone exceed a chunk is cut into pieces.
    """
    cost = np.maximum(breadth, 1.0)
    per_piece = np.maximum(1, (chunk_rays // cost).astype(np.int64))  # samples per piece, per slot
    pieces = np.where(sample_count > 0, -(-sample_count // per_piece), 0)
    piece_slot = np.repeat(np.arange(sample_count.shape[0]), pieces)
    first_piece = np.cumsum(pieces) - pieces
    piece_idx = np.arange(piece_slot.shape[0]) - np.repeat(first_piece, pieces)
    piece_first = piece_idx * per_piece[piece_slot]
    piece_n = np.minimum(per_piece[piece_slot], sample_count[piece_slot] - piece_first)
    piece_cost = piece_n * cost[piece_slot]
    chunk_of_piece = ((np.cumsum(piece_cost) - piece_cost) // chunk_rays).astype(np.int64)
    bounds = np.flatnonzero(np.diff(chunk_of_piece)) + 1
    for sel in np.split(np.arange(piece_slot.shape[0]), bounds):
        if sel.size == 0:
            continue
        n = piece_n[sel]
        slots = np.repeat(piece_slot[sel], n).astype(np.int32)
        starts = np.repeat(piece_first[sel] - (np.cumsum(n) - n), n)
        yield slots, starts + np.arange(slots.shape[0], dtype=np.int64)


def _expected_breadth(rates: np.ndarray) -> np.ndarray:
    """Upper estimate of rays per camera sample per level, (n,), to size chunks."""
    if rates.shape[1] == 0:
        return np.ones(rates.shape[0])
    return np.max(np.cumprod(np.maximum(rates, 1.0), axis=1), axis=1)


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
    geo, env = _geo_env(scene)
    eps = 1e-5 * max(scene.extent, 1e-6)
    for slots, offsets in _chunks(sample_count, _expected_breadth(rates), settings.chunk_rays):
        samples = sample_start[slots] + offsets
        _trace_chunk(scene, accel, geo, env, eps, pixels[slots], samples, slots, rates, seed, stream,
                     settings, sums, psums)
    return TaskResult(sums=sums, pilot=psums)


def _trace_chunk(scene, accel, geo, env, eps, pix, samples, slot_of_root, rates, seed, stream,
                 settings, sums: SampleSums, psums: PilotSums | None) -> None:
    S = pix.shape[0]
    L = rates.shape[1]
    origins, dirs, keys = camera_rays(scene.camera, seed, stream, pix, samples)
    thr = np.ones((S, 3))
    w_rr = np.ones(S)
    pdf = np.zeros(S)
    root = np.arange(S, dtype=np.int32)
    e = np.zeros((S, 3))
    rays_of_root = np.ones(S, np.int64)
    if psums is not None:
        count_per_slot(root, slot_of_root, psums.rays, 0, 1)
    levels = []  # per level: (parent, e, K, r, root) for the backward pass
    parent = np.full(S, -1, np.int32)
    level = 0
    while True:
        prim = accel.intersect(origins, dirs)
        K, r, rr_div, hit_p, hit_n = shade_kernel(
            level, dirs, prim, origins, thr, w_rr, pdf, root, keys, e, slot_of_root, rates, L,
            settings.max_depth, settings.rr_depth, geo, env)
        levels.append((parent, e, K, r, root))
        if psums is not None and level + 1 <= L:
            count_per_slot(root, slot_of_root, psums.n_par, level + 1, 1)
        n_children = int(K.sum())
        if n_children == 0:
            break
        offsets = np.zeros_like(K)
        np.cumsum(K[:-1], out=offsets[1:])
        (origins, dirs, keys, thr, w_rr, pdf, c_root, parent, nee_val,
         sh_o, sh_d, sh_t, has_sh) = spawn_kernel(K, offsets, keys, thr, w_rr, rr_div, root, prim, hit_p,
                                                  hit_n, settings.nee, eps, geo, env)
        root = c_root
        level += 1
        idx = np.flatnonzero(has_sh)
        if idx.size:
            occl = accel.occluded(sh_o[idx], sh_d[idx], sh_t[idx])
            nee_val[idx[occl]] = 0.0
        e = nee_val
        level_rays = np.bincount(root, minlength=S) + np.bincount(root[idx], minlength=S)
        rays_of_root += level_rays
        if psums is not None:
            count_per_slot(root, slot_of_root, psums.rays, min(level, L), 1)
            if idx.size:
                count_per_slot(root[idx], slot_of_root, psums.rays, min(level, L), 1)
    z = levels[-1][1]
    for lev in range(len(levels) - 1, 0, -1):
        par_parent, par_e, par_K, par_r, par_root = levels[lev - 1]
        csum, s1, s2 = reduce_children(levels[lev][0], z, par_e.shape[0])
        if psums is not None and lev <= L:
            pilot_level(lev, par_K, s1, s2, par_root, slot_of_root, psums.s2_sum, psums.h_sum, psums.n_int)
        z = combine_level(par_e, par_K, par_r, csum)
    accumulate_samples(z, slot_of_root, rays_of_root, sums.sum_rgb, sums.count, sums.mean, sums.m2, sums.rays)
