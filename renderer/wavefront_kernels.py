"""The tracer's level loop of one chunk in one numba call: Embree (or the brute force), shading,
spawning and shadow rays for every level, without returning to Python between them.

Why: `renderer.tracer` used to run this loop in Python, five calls and a few array fills per
level. On this 2-core machine each of those returns to Python with the GIL held by the other
rendering thread about half the time, and a thread that waits for the GIL sleeps and is woken
again (~25 us a switch on this VM, from ~780 switches for ~20 ms of extra wall time).
Measured on the low mountain at 128^2, 1 camera sample a pixel in 16^2 tiles: 10.6 ms of CPU on
one thread, 30 ms on two (the same work: 2.4x the user time and 10 ms of kernel time in ~780
context switches), so the second core made small renders 3x slower. Here a chunk enters nogil
code once and leaves once, and a whole task too (render_chunks: the glue between a task's
chunks let go of the GIL half a dozen times a task).

Every task comes here, pilot tasks too (they keep each level's rows in a typed list for the
backward pass, as renderer.tracer._pilot_backward does), on the backends numba can call: Embree's
packets and the brute force; "embreex" keeps the Python loop. The kernels called are the same
ones, in the same order, on the same rows, so the bytes are the same as the Python loop's
(tests/renderer/test_wavefront_kernels.py). bench/tracer_speed.py (step 2b), all cores, numba
over Python loop: Cornell 256^2 in 16^2 tiles at 1 / 4 / 16 spp 3.2x / 2.2x / 1.35x, in 32^2
tiles 2.0x / 1.3x / 1.08x, the pilot's first round 1.3x; low mountain 1.5x / 1.5x / 1.4x,
1.5x / 1.2x / 1.16x, 1.5x.
"""
from __future__ import annotations

import numpy as np
from numba import njit
from numba.typed import List

# numba's cache keys a function on its own file's stamp only: render_chunks' cached code keeps the
# brute force (and the packets' calls) it was compiled with until this file changes too
from .brute_kernels import intersect_all, occluded_all
from .camera import camera_rays_kernel
from .chunk_kernels import chunk_pieces, expected_breadth
from .embree_packets import intersect_packets, occluded_packets
from .shade_kernels import MAX_CHILDREN, apply_shadows, level_kernel
from .tree_kernels import (accumulate_samples, combine_level, count_per_slot, count_shadow_rays, pilot_level,
                           reduce_children, strata_pairs)

BACKEND_PACKETS = 0  # Embree's 8-ray packets; `handle` is the committed scene
BACKEND_BRUTE = 1  # every triangle against every ray; `rows` is brute_kernels.triangle_rows


@njit(cache=True, nogil=True)
def _grown(a, cap, keep):
    """a with cap rows (first `keep` copied; the rest uninitialised): _RaySet's regrowth."""
    out = np.empty((cap,) + a.shape[1:], a.dtype)
    out[:keep] = a[:keep]
    return out


@njit(cache=True, nogil=True)
def _grown_set(rs, cap, keep):
    """A ray set (trace_levels' 10 arrays) with cap rows each, the first `keep` kept."""
    return (_grown(rs[0], cap, keep), _grown(rs[1], cap, keep), _grown(rs[2], cap, keep), _grown(rs[3], cap, keep),
            _grown(rs[4], cap, keep), _grown(rs[5], cap, keep), _grown(rs[6], cap, keep), _grown(rs[7], cap, keep),
            _grown(rs[8], cap, keep), _grown(rs[9], cap, keep))


@njit(cache=True, nogil=True)
def _intersect(backend, handle, rows, org, d, out):
    if backend == BACKEND_PACKETS:
        intersect_packets(handle, org, d, out)
    else:
        intersect_all(rows, org, d, out)


@njit(cache=True, nogil=True)
def _occluded(backend, handle, rows, org, d, tmax, out):
    if backend == BACKEND_PACKETS:
        occluded_packets(handle, org, d, tmax, out)
    else:
        occluded_all(rows, org, d, tmax, out)


@njit(cache=True, nogil=True)
def trace_levels(backend, handle, rows, n, a, b, scratch, f_est, slot_of_root, rates, max_depth, rr_depth, nee,
                 strata, geo, env, rays_of_root, pilot, psums):
    """Trace the n camera rays in set a (first n rows; thr, w_rr, wt, pdf, root filled, and for
    a pilot parent -1 and e 0) to the end of their paths, adding to f_est (S,3) and
    rays_of_root (S,) as renderer.tracer does; pilot: also its statistics into psums = PilotSums'
    (s2_sum, h_sum, n_int, n_par, rays) (slots, L + 1) and pair_sum (slots, K_MODEL - 1)
    (renderer.tracer._pilot_backward); strata: the first split's children in strata (final
    tasks; renderer.strata).

    a, b: the two ray sets, each (org (c,3) f32, dir (c,3) f32, key (c,) u64, thr (c,3) f64,
    w_rr, wt, pdf (c,) f64, root, parent (c,) i32, e (c,3) f64), all of one capacity c per set;
    scratch: (K (c,) i32, r (c,) f64, sh_o, sh_d (s,3) f32, sh_t (s,) f32, sh_owner (s,) i32,
    sh_val (s,3) f64). Sets grow here as in renderer.tracer (_RaySet.ensure,
    _LevelScratch.ensure). Returns (a, b, scratch), the possibly regrown arrays, in the order
    they came in, for the caller to keep for its next chunk.
    """
    cur, nxt = a, b
    L = rates.shape[1]
    split = strata and not pilot  # the pilot's children stay independent (renderer.strata)
    state = np.zeros(3, np.int64)
    swapped = False
    level = 0
    levels = List()  # pilot only, per level: (parent, e, K, r, root, key) for the backward pass
    if pilot:
        count_per_slot(cur[7][:n], slot_of_root, psums[4], 0, 1)
    while True:
        c_org, c_dir, c_key, c_thr, c_wrr, c_wt, c_pdf, c_root, c_par, c_e = cur
        prim = np.empty(n, np.int32)
        _intersect(backend, handle, rows, c_org[:n], c_dir[:n], prim)
        if n > nxt[2].shape[0]:  # nxt.ensure(n)
            nxt = _grown_set(nxt, max(n, int(1.5 * nxt[2].shape[0])), 0)
        scratch = _ensure_scratch(n, nxt[2].shape[0] + n, 0, scratch)
        state[:] = 0
        while True:
            n_org, n_dir, n_key, n_thr, n_wrr, n_wt, n_pdf, n_root, n_par, n_e = nxt
            K, r_out, sh_o, sh_d, sh_t, sh_owner, sh_val = scratch
            if level_kernel(level, n, c_org, c_dir, prim, c_thr, c_wrr, c_wt, c_pdf, c_root, c_key, pilot, c_e,
                            f_est, slot_of_root, rates, L, max_depth, rr_depth, nee, split, geo, env, K, r_out,
                            n_org, n_dir, n_key, n_thr, n_wrr, n_wt, n_pdf, n_root, n_par, n_e,
                            sh_o, sh_d, sh_t, sh_owner, sh_val, rays_of_root, state):
                break
            # out of child rows mid-level: grow, keep what was written, resume where it stopped
            nxt = _grown_set(nxt, int(1.5 * n_key.shape[0]) + MAX_CHILDREN, state[1])
            scratch = _ensure_scratch(n, nxt[2].shape[0] + n, state[2], scratch)
        M, n_sh = state[1], state[2]
        if n_sh:
            occl = np.empty(n_sh, np.bool_)
            _occluded(backend, handle, rows, sh_o[:n_sh], sh_d[:n_sh], sh_t[:n_sh], occl)
            apply_shadows(n_sh, occl, sh_owner, sh_val, n_wt, n_root, c_wt, c_root, f_est, pilot, n_e, c_e)
        if pilot:
            # keys only for the level-1 rays, whose sibling pairs strata_pairs reads
            levels.append((c_par[:n].copy(), c_e[:n].copy(), K[:n].copy(), r_out[:n].copy(), c_root[:n].copy(),
                           c_key[:n if level == 1 else 0].copy()))
            if level + 1 <= L:
                count_per_slot(c_root[:n], slot_of_root, psums[3], level + 1, 1)
            count_per_slot(n_root[:M], slot_of_root, psums[4], min(level + 1, L), 1)
            if n_sh:
                count_shadow_rays(n_sh, sh_owner, n_root, c_root, slot_of_root, psums[4], min(level + 1, L))
        if M == 0:
            break
        level += 1
        cur, nxt = nxt, cur
        swapped = not swapped
        n = M
    if pilot:
        _backward(levels, slot_of_root, L, psums)
    if swapped:
        return nxt, cur, scratch
    return cur, nxt, scratch


@njit(cache=True, nogil=True)
def _backward(levels, slot_of_root, L, psums):
    """renderer.tracer._pilot_backward over the levels trace_levels kept."""
    z = levels[len(levels) - 1][1]
    for lev in range(len(levels) - 1, 0, -1):
        par_parent, par_e, par_K, par_r, par_root, _ = levels[lev - 1]
        csum, s1, s2 = reduce_children(levels[lev][0], z, par_e.shape[0])
        if lev <= L:
            pilot_level(lev, par_K, s1, s2, par_root, slot_of_root, psums[0], psums[1], psums[2])
        if lev == 1 and L >= 1:
            strata_pairs(levels[1][0], levels[1][5], z, par_K, par_root, slot_of_root, psums[5])
        z = combine_level(par_e, par_K, par_r, csum)


@njit(cache=True, nogil=True)
def _ensure_scratch(n, n_children, keep, scratch):
    """_LevelScratch.ensure on scratch (trace_levels' 7 arrays): capacity for n parents and
    n_children shadow rays, keeping the first `keep` shadow rows."""
    K, r_out, sh_o, sh_d, sh_t, sh_owner, sh_val = scratch
    if n > K.shape[0]:
        cap = max(n, int(1.5 * K.shape[0]))
        K = np.empty(cap, np.int32)
        r_out = np.empty(cap)
    if n_children > sh_owner.shape[0]:
        sh_o, sh_d, sh_t = _grown(sh_o, n_children, keep), _grown(sh_d, n_children, keep), \
            _grown(sh_t, n_children, keep)
        sh_owner, sh_val = _grown(sh_owner, n_children, keep), _grown(sh_val, n_children, keep)
    return K, r_out, sh_o, sh_d, sh_t, sh_owner, sh_val


@njit(cache=True, nogil=True)
def render_chunk(backend, handle, rows, cam, seed, stream, pixels, first, count, slot_of_root, a, b, scratch, rates,
                 max_depth, rr_depth, nee, strata, geo, env, sums, pilot, psums):
    """One chunk of renderer.tracer.render_task, camera rays to the accumulators (and, pilot,
    the statistics in psums, as trace_levels takes them): runs (pixels, first sample, samples)
    (P,) int64, slot_of_root (S,) i32 the task slot of each of the S = sum(count) camera samples;
    cam = (pos, fwd, right, up (3,) f64, tan_h, tan_v, width, height); sums = SampleSums' arrays
    in accumulate_samples' order. Returns the ray sets as trace_levels does."""
    S = slot_of_root.shape[0]
    if S > a[2].shape[0]:  # cur.ensure(S)
        a = _grown_set(a, max(S, int(1.5 * a[2].shape[0])), 0)
    org, dr, key, thr, w_rr, wt, pdf, root, parent, e = a
    camera_rays_kernel(cam[0], cam[1], cam[2], cam[3], cam[4], cam[5], cam[6], cam[7], seed, stream, pixels,
                       first, count, org, dr, key)
    odd = np.empty(S, np.bool_)  # each camera sample's index parity (the halves of SampleSums)
    s = 0
    for i in range(pixels.shape[0]):
        for j in range(count[i]):
            thr[s, 0] = thr[s, 1] = thr[s, 2] = 1.0
            w_rr[s] = wt[s] = 1.0
            pdf[s] = 0.0
            root[s] = s
            if pilot:
                parent[s] = -1
                e[s, 0] = e[s, 1] = e[s, 2] = 0.0
            odd[s] = ((first[i] + j) & 1) == 1
            s += 1
    f_est = np.zeros((S, 3))
    rays_of_root = np.ones(S, np.int64)
    a, b, scratch = trace_levels(backend, handle, rows, S, a, b, scratch, f_est, slot_of_root, rates, max_depth,
                                 rr_depth, nee, strata, geo, env, rays_of_root, pilot, psums)
    accumulate_samples(f_est, slot_of_root, rays_of_root, odd, sums[0], sums[1], sums[2], sums[3], sums[4], sums[5],
                       sums[6], sums[7], sums[8])
    return a, b, scratch


@njit(cache=True, nogil=True)
def render_chunks(backend, handle, rows, cam, seed, stream, pixels, sample_start, sample_count, chunk_rays,
                  a, b, scratch, rates, max_depth, rr_depth, nee, strata, geo, env, sums, pilot, psums):
    """A whole task in one call: its camera samples cut into chunks (chunk_kernels.chunk_pieces
    on the rates' expected breadth, as renderer.tracer._chunks), each chunk's runs gathered
    (pixel, first sample index, samples) and traced by render_chunk, in order. pixels,
    sample_start, sample_count (n,) int64 the task's. Returns the ray sets as render_chunk.

    Why one call: the Python between a task's chunk calls (the gathers, np.repeat, the cut) let
    go of the GIL half a dozen times a task, and on two threads each return could wait for the
    other thread (the module docstring): the low mountain at 128^2, 16 tiles at 1 spp, 2 threads,
    5.9-6.3 -> 3.8-4.7 ms; the pilot's first round 3.5-4.4 -> 3.2-3.9 ms; at 4 spp alike."""
    slot, first, count, start = chunk_pieces(sample_count, expected_breadth(rates), chunk_rays)
    for k in range(start.shape[0] - 1):
        lo, hi = start[k], start[k + 1]
        runs_pixel = np.empty(hi - lo, np.int64)
        runs_first = np.empty(hi - lo, np.int64)
        n_samples = 0
        for i in range(hi - lo):
            runs_pixel[i] = pixels[slot[lo + i]]
            runs_first[i] = sample_start[slot[lo + i]] + first[lo + i]
            n_samples += count[lo + i]
        slot_of_root = np.empty(n_samples, np.int32)  # np.repeat(slots, count)
        q = 0
        for i in range(hi - lo):
            for _ in range(count[lo + i]):
                slot_of_root[q] = slot[lo + i]
                q += 1
        a, b, scratch = render_chunk(backend, handle, rows, cam, seed, stream, runs_pixel, runs_first,
                                     count[lo:hi], slot_of_root, a, b, scratch, rates, max_depth, rr_depth, nee, strata,
                                     geo, env, sums, pilot, psums)
    return a, b, scratch
