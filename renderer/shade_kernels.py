"""Numba kernels of one wavefront level: shade the hits of a batch of rays, spawn their children.

A level-i ray that hits a surface makes the (i+1)-th intersection, which spawns K level-(i+1) rays,
K = floor(r) + Bernoulli(frac(r)) for the rate r in force there (r < 1 is Russian roulette); the
parent later weights the sum of its children by 1/r (method.md (d3), the "weighted" scheme). Each
child carries its own next-event light sample: NEE is split and roulette-d with the continuation.

Values are in pixel units with the path throughput T included but *not* the 1/r weights, which
the backward pass (`tree_kernels`) applies: so a ray's value is exactly the Z of method.md.

`geo` = (normal (T,3), material (T,), albedo (M,3), emission (M,3), two_sided (M,) bool,
         emit_tri (E,), emit_cdf (E,), v0 (T,3), e1 (T,3), e2 (T,3))
`env` = (kind, color (3,), zenith (3,), horizon (3,), ground (3,), sun_dir (3,), sun_radiance (3,),
         sun_cos_half, emit_area, p_area, p_sun)   p_area/p_sun: probability NEE picks that light
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from .compiled import ENV_CONSTANT, ENV_SKY
from .rng import DIM_DIR_U, DIM_DIR_V, DIM_LIGHT_PICK, DIM_LIGHT_TRI, DIM_LIGHT_U, DIM_LIGHT_V, DIM_SPLIT
from .rng import child_key, uniform
from .sampling import INV_PI, cone_direction, cosine_hemisphere, power_heuristic, triangle_point

MAX_CHILDREN = 64  # hard cap on rays spawned at one intersection (breadth guard; the rate solver stays below)
RR_MAX_Q = 0.95  # Mitsuba's cap on the classic roulette continuation probability


@njit(cache=True, inline="always")
def _sky(env, dx, dy, dz):
    """Radiance of the environment without the sun disc."""
    kind = env[0]
    if kind == ENV_CONSTANT:
        return env[1][0], env[1][1], env[1][2]
    if kind == ENV_SKY:
        if dy >= 0.0:
            z, h = env[2], env[3]
            return h[0] + (z[0] - h[0]) * dy, h[1] + (z[1] - h[1]) * dy, h[2] + (z[2] - h[2]) * dy
        g = env[4]
        return g[0], g[1], g[2]
    return 0.0, 0.0, 0.0


@njit(cache=True, inline="always")
def _sun_pdf(env):
    """Solid-angle pdf with which NEE samples a direction inside the sun's cone."""
    return env[10] / (2.0 * math.pi * (1.0 - env[7]))


@njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def shade_kernel(level, dirs, prim, origins, thr, w_rr, bsdf_pdf, root, keys, e,
                 slot_of_root, rates, n_rate_levels, max_depth, rr_depth, geo, env):
    """Shade the hits of level-`level` rays (n of them).

    In:  dirs/origins (n,3) f32, prim (n,) i32 (-1 = miss), thr (n,3) f64 path
         throughput, w_rr (n,) f64 product of 1/q of the classic roulette so far, bsdf_pdf (n,)
         solid-angle pdf the ray's direction was sampled with (0: no MIS, e.g. camera rays),
         root (n,) i32 camera sample of the ray, keys (n,) u64, slot_of_root (S,) i32 pixel slot,
         rates (slots, L) f64.
    In/out: e (n,3) f64, the ray's own radiance (NEE already added by the caller); emission or
         sky found by this ray is added here.
    Out: K (n,) i32 children to spawn, r (n,) f64 rate used (the 1/r weight), rr_div (n,) f64
         (q when the classic roulette chose r, else 1), hit_p (n,3) f64, hit_n (n,3) f64 unit
         normal on the side the ray came from.
    """
    normal, material, albedo, emission, two_sided, v0 = geo[0], geo[1], geo[2], geo[3], geo[4], geo[7]
    emit_area, p_area = env[8], env[9]
    has_sun = env[0] == ENV_SKY and (env[6][0] > 0.0 or env[6][1] > 0.0 or env[6][2] > 0.0)
    n = dirs.shape[0]
    K = np.zeros(n, np.int32)
    r_out = np.ones(n)
    rr_div = np.ones(n)
    hit_p = np.zeros((n, 3))
    hit_n = np.zeros((n, 3))
    intersection = level + 1
    for k in range(n):
        dx, dy, dz = float(dirs[k, 0]), float(dirs[k, 1]), float(dirs[k, 2])
        t = prim[k]
        if t < 0:
            sr, sg, sb = _sky(env, dx, dy, dz)
            if has_sun:
                sd = env[5]
                if dx * sd[0] + dy * sd[1] + dz * sd[2] >= env[7]:
                    w = 1.0
                    if bsdf_pdf[k] > 0.0:
                        w = power_heuristic(bsdf_pdf[k], _sun_pdf(env))
                    sr += w * env[6][0]
                    sg += w * env[6][1]
                    sb += w * env[6][2]
            e[k, 0] += thr[k, 0] * sr
            e[k, 1] += thr[k, 1] * sg
            e[k, 2] += thr[k, 2] * sb
            continue
        nx, ny, nz = normal[t, 0], normal[t, 1], normal[t, 2]
        cos_in = -(dx * nx + dy * ny + dz * nz)
        if cos_in == 0.0:
            continue  # grazing: no area seen, nothing reflected
        ox, oy, oz = float(origins[k, 0]), float(origins[k, 1]), float(origins[k, 2])
        # distance to the hit triangle's plane, in float64 (embreex returns only the id)
        tt = ((v0[t, 0] - ox) * nx + (v0[t, 1] - oy) * ny + (v0[t, 2] - oz) * nz) / -cos_in
        m = material[t]
        front = cos_in > 0.0
        if not front and not two_sided[m]:
            continue  # a one-sided surface seen from behind is black and ends the path (Mitsuba)
        if not front:
            nx, ny, nz, cos_in = -nx, -ny, -nz, -cos_in
        em = emission[m]
        if em[0] > 0.0 or em[1] > 0.0 or em[2] > 0.0:
            w = 1.0
            if bsdf_pdf[k] > 0.0 and p_area > 0.0:
                pl = p_area * tt * tt / (cos_in * emit_area)
                w = power_heuristic(bsdf_pdf[k], pl)
            e[k, 0] += w * thr[k, 0] * em[0]
            e[k, 1] += w * thr[k, 1] * em[1]
            e[k, 2] += w * thr[k, 2] * em[2]
        if intersection >= max_depth:
            continue
        a = albedo[m]
        amax = max(a[0], max(a[1], a[2]))
        if amax <= 0.0:
            continue
        hit_p[k, 0] = ox + tt * dx
        hit_p[k, 1] = oy + tt * dy
        hit_p[k, 2] = oz + tt * dz
        hit_n[k, 0], hit_n[k, 1], hit_n[k, 2] = nx, ny, nz
        if intersection <= n_rate_levels:
            r = rates[slot_of_root[root[k]], intersection - 1]
        elif intersection >= rr_depth:
            tmax = max(thr[k, 0] * a[0], max(thr[k, 1] * a[1], thr[k, 2] * a[2])) * w_rr[k]
            r = min(tmax, RR_MAX_Q)
            rr_div[k] = r
        else:
            r = 1.0
        r = min(r, float(MAX_CHILDREN))
        if r <= 0.0:
            continue
        fl = math.floor(r)
        kk = int(fl)
        if uniform(keys[k], DIM_SPLIT) < r - fl:
            kk += 1
        K[k] = kk
        r_out[k] = r
    return K, r_out, rr_div, hit_p, hit_n


@njit(cache=True, inline="always")
def _pick_emitter(cdf, u):
    lo, hi = 0, cdf.shape[0] - 1
    while lo < hi:
        mid = (lo + hi) // 2
        if cdf[mid] <= u:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def spawn_kernel(K, offsets, keys, thr, w_rr, rr_div, root, prim, hit_p, hit_n, nee, eps, geo, env):
    """Children of every parent with K > 0; parent k's children are offsets[k] .. offsets[k]+K[k]-1.

    Returns child arrays (M = total children): origins, dirs (M,3) f32, keys (M,) u64,
    thr (M,3), w_rr (M,), bsdf_pdf (M,), root (M,) i32, parent (M,) i32, nee_val (M,3) (the
    unoccluded NEE estimate), and the shadow rays sh_o, sh_d (M,3) f32, sh_t (M,) f32, has_sh (M,) bool.
    """
    material, albedo, emission, two_sided = geo[1], geo[2], geo[3], geo[4]
    normal, emit_tri, emit_cdf, v0, e1, e2 = geo[0], geo[5], geo[6], geo[7], geo[8], geo[9]
    emit_area, p_area, p_sun = env[8], env[9], env[10]
    n = K.shape[0]
    M = offsets[n - 1] + K[n - 1] if n > 0 else 0
    c_o = np.empty((M, 3), np.float32)
    c_d = np.empty((M, 3), np.float32)
    c_key = np.empty(M, np.uint64)
    c_thr = np.empty((M, 3))
    c_wrr = np.empty(M)
    c_pdf = np.zeros(M)
    c_root = np.empty(M, np.int32)
    c_parent = np.empty(M, np.int32)
    nee_val = np.zeros((M, 3))
    sh_o = np.zeros((M, 3), np.float32)
    sh_d = np.zeros((M, 3), np.float32)
    sh_t = np.zeros(M, np.float32)
    has_sh = np.zeros(M, np.bool_)
    for k in range(n):
        if K[k] == 0:
            continue
        a = albedo[material[prim[k]]]
        px, py, pz = hit_p[k, 0], hit_p[k, 1], hit_p[k, 2]
        nx, ny, nz = hit_n[k, 0], hit_n[k, 1], hit_n[k, 2]
        ox, oy, oz = px + eps * nx, py + eps * ny, pz + eps * nz
        for j in range(K[k]):
            c = offsets[k] + j
            kc = child_key(keys[k], j)
            c_key[c] = kc
            c_root[c] = root[k]
            c_parent[c] = k
            c_wrr[c] = w_rr[k] / rr_div[k]
            for ch in range(3):
                c_thr[c, ch] = thr[k, ch] * a[ch]
            dx, dy, dz, cos_t = cosine_hemisphere(uniform(kc, DIM_DIR_U), uniform(kc, DIM_DIR_V), nx, ny, nz)
            c_o[c, 0], c_o[c, 1], c_o[c, 2] = ox, oy, oz
            c_d[c, 0], c_d[c, 1], c_d[c, 2] = dx, dy, dz
            if not nee:
                continue
            c_pdf[c] = cos_t * INV_PI
            if p_area <= 0.0 and p_sun <= 0.0:
                continue
            use_area = p_area > 0.0 and (p_sun <= 0.0 or uniform(kc, DIM_LIGHT_PICK) < p_area)
            if use_area:
                t = emit_tri[_pick_emitter(emit_cdf, uniform(kc, DIM_LIGHT_TRI))]
                b1, b2 = triangle_point(uniform(kc, DIM_LIGHT_U), uniform(kc, DIM_LIGHT_V))
                lx = v0[t, 0] + b1 * e1[t, 0] + b2 * e2[t, 0] - px
                ly = v0[t, 1] + b1 * e1[t, 1] + b2 * e2[t, 1] - py
                lz = v0[t, 2] + b1 * e1[t, 2] + b2 * e2[t, 2] - pz
                d2 = lx * lx + ly * ly + lz * lz
                if d2 <= 0.0:
                    continue
                dist = math.sqrt(d2)
                lx, ly, lz = lx / dist, ly / dist, lz / dist
                cos_x = lx * nx + ly * ny + lz * nz
                cos_l = -(lx * normal[t, 0] + ly * normal[t, 1] + lz * normal[t, 2])
                if two_sided[material[t]]:
                    cos_l = abs(cos_l)
                if cos_x <= 0.0 or cos_l <= 0.0:
                    continue
                pl = p_area * d2 / (cos_l * emit_area)
                le = emission[material[t]]
                tmax = dist - 2.0 * eps
            else:
                sd = env[5]
                lx, ly, lz = cone_direction(uniform(kc, DIM_LIGHT_U), uniform(kc, DIM_LIGHT_V), env[7],
                                            sd[0], sd[1], sd[2])
                cos_x = lx * nx + ly * ny + lz * nz
                if cos_x <= 0.0:
                    continue
                pl = p_sun / (2.0 * math.pi * (1.0 - env[7]))
                le = env[6]
                tmax = 1e30
            if tmax <= 0.0:
                continue
            w = power_heuristic(pl, cos_x * INV_PI) * cos_x * INV_PI / pl
            for ch in range(3):
                nee_val[c, ch] = thr[k, ch] * a[ch] * le[ch] * w
            sh_o[c, 0], sh_o[c, 1], sh_o[c, 2] = ox, oy, oz
            sh_d[c, 0], sh_d[c, 1], sh_d[c, 2] = lx, ly, lz
            sh_t[c] = tmax
            has_sh[c] = True
    return c_o, c_d, c_key, c_thr, c_wrr, c_pdf, c_root, c_parent, nee_val, sh_o, sh_d, sh_t, has_sh
