"""Numba kernels of one wavefront level: shade the hits of a batch of rays, spawn their children.

A level-i ray that hits a surface makes the (i+1)-th intersection, which spawns K level-(i+1) rays,
K = floor(r) + Bernoulli(frac(r)) for the rate r in force there (r < 1 is Russian roulette); the
parent weights the sum of its children by 1/r (method.md (d3), the "weighted" scheme). Each child
carries its own next-event light sample: NEE is split and roulette-d with the continuation at the
rate levels. Where the classic roulette acts (beyond them), the vertex's NEE comes first and
belongs to the vertex's own ray, as in Mitsuba's `path`: the roulette ends only the continuation.

Where the first intersection splits into K >= 2 children outside the pilot (`strata`), child j's
direction pair goes into cell j of K equal-area cells (renderer.strata): the sum of the K keeps
its expectation and loses the between-cell variance (renderer.variance.strata_reduction).

A ray's value e is in pixel units with the path throughput T included but *not* the 1/r weights:
so Z = e + (1/r) sum(children's Z) is exactly the Z of method.md. Expanding that recursion, the
camera sample's estimate is F = sum over its rays of w * e with w the product of 1/r over the
ray's ancestors, which `level_kernel` adds up level by level (no backward pass for F).

`level_kernel` shades a level's hits and spawns their children in one pass: as two kernels, the
spawn pass re-read every parent and recomputed its hit (measured: the fused pass takes ~15% less
of the tracer's non-Embree time). Tried (session 9, not kept): the children's directions
and NEE moved out of this loop into branch-free passes that LLVM vectorises (flat views of the
(n,3) arrays, the emitting triangle from an alias table): those passes ran at 5-7 ns a ray where
the loop spends ~28 + ~29 ns on a child's direction and NEE, but the scalar emitter pick (the
table reads are gathers, which LLVM would not vectorise) and the pass packing the valid shadow
rays cost 16-17 ns each, and the extra passes over memory ate the rest: the whole render was
0.96x as fast (Cornell 256^2, 6 interleaved pairs of processes). A second try without the
packing pass (invalid shadow rows skipped while Embree's packets are filled, their NEE added from
the child's own row) and with the emitter picked by comparisons against the cdf and selects was
0.96x too: the NEE loop did not vectorise (28 ns a row), because LLVM does not hoist the emitter
table's loads out of a loop that stores to other arrays (it cannot rule out aliasing). With the
two emitters' fields copied into locals before the loop it ran at 8.7 ns a row, vectorised, in
isolation, and in the render (two emitters hoisted by hand, a prototype) 39 ms against 92; but
the level kernel still took 150 ms against 320 for the fused one, Embree's occlusion call
18 ms more (it skips the invalid rows while filling its packets) and the NEE's addition 47 ms
against 27: 1.015x over 6 interleaved pairs, ~5% by the breakdown, within the host's noise.
Not worth its second code path.

The kernels write into caller-owned buffers (`tracer` reuses them across levels and chunks): the
first `n` rows of each array are the level's rays, the rest is spare capacity.

`geo` = (normal (T,3), material (T,), albedo (M,3), emission (M,3), two_sided (M,) bool,
         v0 (T,3), emit_cdf (E,), emitters (E,17), offset (T,))
         emitters: per emitting triangle v0, e1, e2, normal, emission, two_sided (1.0 or 0.0),
         offset, so that NEE reads one row (no triangle -> material -> property chain of loads)
         offset: how far a ray leaves triangle t along its normal, world units (renderer.tracer)
`env` = (kind, color (3,), zenith (3,), horizon (3,), ground (3,), sun_dir (3,), sun_radiance (3,),
         sun_cos_half, emit_area, p_area, p_sun)   p_area/p_sun: probability NEE picks that light
"""
from __future__ import annotations

import math

from numba import int64, njit, uint64

from .compiled import ENV_CONSTANT, ENV_SKY
from .rng import DIM_LIGHT_PICK, DIM_LIGHT_UV, DIM_SPLIT
from .rng import child_key, key_pair, uniform, uniform_pair
from .strata import shape, to_cell_of
from .sampling import INV_PI, PI, cone_direction, cosine_hemisphere, power_heuristic, triangle_point

MAX_CHILDREN = 64  # hard cap on rays spawned at one intersection (breadth guard; the rate solver stays below)
RR_MAX_Q = 0.95  # Mitsuba's cap on the classic roulette continuation probability


@njit(cache=True, inline="always")
def _sun_pdf(env):
    """Solid-angle pdf with which NEE samples a direction inside the sun's cone."""
    return env[10] / (2.0 * math.pi * (1.0 - env[7]))


@njit(cache=True, inline="always")
def _hit_frame(normal, v0, t, ox, oy, oz, dx, dy, dz):
    """Distance to triangle t's plane (float64: embreex returns only the id), the unit normal on
    the side the ray came from, and the cosine there (0 = grazing: the distance is then garbage
    and unused). One return statement: numba compiles inlined early tuple returns into slow code."""
    nx, ny, nz = normal[t, 0], normal[t, 1], normal[t, 2]
    cos_in = -(dx * nx + dy * ny + dz * nz)
    tt = ((v0[t, 0] - ox) * nx + (v0[t, 1] - oy) * ny + (v0[t, 2] - oz) * nz) / -cos_in
    sign = 1.0 if cos_in >= 0.0 else -1.0
    return tt, sign * nx, sign * ny, sign * nz, sign * cos_in


@njit(cache=True, inline="always")
def _pick_emitter(cdf, u):
    """First index with cdf > u (cdf[-1] = 1 > u). Branch-free binary search: the trip count
    depends only on len(cdf) and the data-dependent step is a conditional move (a branch here
    was mispredicted half the time)."""
    base = 0
    size = cdf.shape[0]
    while size > 1:
        half = size >> 1
        base = base + half if cdf[base + half - 1] <= u else base
        size -= half
    return base


@njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def level_kernel(level, n, origins, dirs, prim, thr, w_rr, wt, bsdf_pdf, root, keys, keep_e, e, f_est,
                 slot_of_root, rates, n_rate_levels, max_depth, rr_depth, nee, strata, geo, env, K, r_out,
                 c_org, c_dir, c_key, c_thr, c_wrr, c_wt, c_pdf, c_root, c_parent, c_e,
                 sh_o, sh_d, sh_t, sh_owner, sh_val, rays_of_root, state):
    """Shade the hits of the n level-`level` rays and spawn their children, in one pass.

    In:  origins/dirs (n,3) f32, prim (n,) i32 (-1 = miss), thr (n,3) f64 path throughput,
         w_rr (n,) product of 1/q of the classic roulette so far, wt (n,) product of 1/r over the
         ray's ancestors, bsdf_pdf (n,) solid-angle pdf the ray's direction was sampled with
         (0: no MIS, e.g. camera rays), root (n,) i32 camera sample of the ray, keys (n,) u64,
         slot_of_root (S,) i32 pixel slot, rates (slots, L) f64; strata: the first
         intersection's split children in strata (final tasks; a pilot's stay independent).
    In/out: f_est (S,3) camera-sample estimates: wt * (emission or sky found here) is added at
         the ray's root. keep_e (pilot tasks): e (n,3), the ray's own radiance (NEE already in),
         gets it too (unweighted), and K (n,) i32 children, r_out (n,) rate used (the 1/r weight)
         are written for the backward pass; otherwise e, K and r_out are not touched.
         rays_of_root (S,) i64 += every ray cast (children and shadow rays).
         state (3,) i64 = (first parent to do, children so far, shadow rays so far): (0, 0, 0)
         on the first call.
    Out: children, parent-major (parent k's children are the K rows after those of parents < k):
         c_* rows (origin f32, direction f32, key, throughput, w_rr, wt, bsdf pdf, root; keep_e:
         parent row and e = 0); shadow rays packed into sh_o, sh_d (f32), sh_t (f32 max
         distance), sh_owner (i32 owner: child row, or -(k + 1) for parent k where the classic
         roulette acts), sh_val (f64 RGB, the unoccluded NEE estimate without wt). sh_* need as
         many rows as c_* plus n (one vertex NEE per parent at most).
    Returns True when all n are done; False when the next parent's children do not fit in the
    c_* rows: state says where it stopped; grow the buffers (keeping their rows) and call again.

    Array indices are uint64: numba adds a negative-index fix-up to every signed one.
    """
    # Everything the loop reads from geo/env is unpacked here: array views or tuple items taken
    # inside the loop cost a reference-count update each, and short-circuit and/or on them
    # compiled to code several times slower (measured).
    normal, material, albedo, emission, two_sided = geo[0], geo[1], geo[2], geo[3], geo[4]
    v0, emit_cdf, emitters, offset = geo[5], geo[6], geo[7], geo[8]
    sky = env[0] == ENV_SKY
    const = env[0] == ENV_CONSTANT
    c_r, c_g, c_b = env[1][0], env[1][1], env[1][2]
    z_r, z_g, z_b = env[2][0], env[2][1], env[2][2]
    h_r, h_g, h_b = env[3][0], env[3][1], env[3][2]
    g_r, g_g, g_b = env[4][0], env[4][1], env[4][2]
    sd_x, sd_y, sd_z = env[5][0], env[5][1], env[5][2]
    sun_r, sun_g, sun_b = env[6][0], env[6][1], env[6][2]
    sun_cos, emit_area, p_area, p_sun = env[7], env[8], env[9], env[10]
    has_sun = sky and max(sun_r, max(sun_g, sun_b)) > 0.0
    sun_pdf = _sun_pdf(env)
    area_pdf = p_area / emit_area
    light = nee and (p_area > 0.0 or p_sun > 0.0)
    has_area = p_area > 0.0
    pick = has_area and p_sun > 0.0
    intersection = level + 1
    may_continue = intersection < max_depth
    cap = uint64(c_key.shape[0])
    sh_cap = uint64(sh_owner.shape[0])
    first = uint64(state[1])
    n_sh = uint64(state[2])
    strat_first = strata and level == 0
    for k0 in range(state[0], n):
        k = uint64(k0)
        kk = uint64(0)
        r = 1.0
        q = 1.0
        dx, dy, dz = float(dirs[k, 0]), float(dirs[k, 1]), float(dirs[k, 2])
        ox, oy, oz = float(origins[k, 0]), float(origins[k, 1]), float(origins[k, 2])
        t = prim[k]
        tu = uint64(max(t, 0))
        er, eg, eb = 0.0, 0.0, 0.0
        tt, nx, ny, nz = 0.0, 0.0, 0.0, 1.0
        m = uint64(0)
        a_r, a_g, a_b = 0.0, 0.0, 0.0
        if t < 0:
            sr, sg, sb = 0.0, 0.0, 0.0
            if const:
                sr, sg, sb = c_r, c_g, c_b
            elif sky:
                if dy >= 0.0:
                    sr, sg, sb = h_r + (z_r - h_r) * dy, h_g + (z_g - h_g) * dy, h_b + (z_b - h_b) * dy
                else:
                    sr, sg, sb = g_r, g_g, g_b
                if has_sun:
                    if dx * sd_x + dy * sd_y + dz * sd_z >= sun_cos:
                        w = 1.0
                        if bsdf_pdf[k] > 0.0:
                            w = power_heuristic(bsdf_pdf[k], sun_pdf)
                        sr += w * sun_r
                        sg += w * sun_g
                        sb += w * sun_b
            er += thr[k, 0] * sr
            eg += thr[k, 1] * sg
            eb += thr[k, 2] * sb
        else:
            tt, nx, ny, nz, cos_in = _hit_frame(normal, v0, tu, ox, oy, oz, dx, dy, dz)
            m = uint64(material[tu])
            # grazing sees no area; a one-sided surface seen from behind is black and ends the path
            lit = cos_in != 0.0
            if not two_sided[m]:
                if dx * normal[tu, 0] + dy * normal[tu, 1] + dz * normal[tu, 2] >= 0.0:
                    lit = False
            if lit:
                em_r, em_g, em_b = emission[m, 0], emission[m, 1], emission[m, 2]
                if max(em_r, max(em_g, em_b)) > 0.0:
                    w = 1.0
                    if bsdf_pdf[k] > 0.0:
                        if p_area > 0.0:
                            w = power_heuristic(bsdf_pdf[k], p_area * tt * tt / (cos_in * emit_area))
                    er += w * thr[k, 0] * em_r
                    eg += w * thr[k, 1] * em_g
                    eb += w * thr[k, 2] * em_b
                a_r, a_g, a_b = albedo[m, 0], albedo[m, 1], albedo[m, 2]
                if may_continue:
                    if max(a_r, max(a_g, a_b)) > 0.0:
                        if intersection <= n_rate_levels:
                            r = rates[slot_of_root[root[k]], intersection - 1]
                        elif intersection >= rr_depth:
                            r = min(max(thr[k, 0] * a_r, max(thr[k, 1] * a_g, thr[k, 2] * a_b)) * w_rr[k], RR_MAX_Q)
                            q = r
                        r = min(r, float(MAX_CHILDREN))
                        if r > 0.0:
                            fl = math.floor(r)
                            kk = uint64(fl)
                            if r > fl:  # no hash for a whole rate (all of a uniform render's first levels)
                                if uniform(keys[k], DIM_SPLIT) < r - fl:
                                    kk += uint64(1)
                        else:
                            r = 1.0
        # Where the classic roulette acts, the vertex's NEE is taken before it (as Mitsuba does):
        # the roulette then only ends the continuation, not the direct light found here. Measured,
        # uniform Cornell / radiosity box 256^2: NEE roulette-d with the continuation had 1.18x /
        # 1.32x the variance per sample of no roulette at all for ~the same time.
        vertex_nee = light and q != 1.0
        n_loop = kk
        if vertex_nee and kk == 0:
            n_loop = uint64(1)
        if first + kk > cap or n_sh + n_loop > sh_cap:
            state[0], state[1], state[2] = k0, first, n_sh
            return False
        s = root[k]
        wk = wt[k]
        if max(er, max(eg, eb)) > 0.0:  # most rays find no light: skip the read-modify-write
            f_est[s, 0] += wk * er
            f_est[s, 1] += wk * eg
            f_est[s, 2] += wk * eb
        if keep_e:
            e[k, 0] += er
            e[k, 1] += eg
            e[k, 2] += eb
            K[k] = kk
            r_out[k] = r
        if n_loop == 0:
            continue
        eps = offset[tu]  # this triangle's own (renderer.tracer.OFFSET_REL)
        sx, sy, sz = ox + tt * dx + eps * nx, oy + tt * dy + eps * ny, oz + tt * dz + eps * nz
        tr, tg, tb = thr[k, 0] * a_r, thr[k, 1] * a_g, thr[k, 2] * a_b
        c_weight, wrr = wk, w_rr[k]
        if r != 1.0:  # no division where the rate is 1 (most of a uniform render)
            inv_r = 1.0 / r
            c_weight *= inv_r
            if q != 1.0:  # q is r where the classic roulette chose it
                wrr *= inv_r
        key = keys[k]
        sh_first = n_sh
        # the first intersection's split puts its children's directions in strata (renderer.strata)
        strat = strat_first and kk >= uint64(2)
        s_q, s_rem = int64(0), int64(0)
        if strat:
            _, s_q, s_rem = shape(int64(kk))
        for j in range(n_loop):
            c = first + j
            kc = child_key(key, j)
            # j == kk only for the NEE of a vertex whose continuation the roulette ended: no
            # child, the light samples child 0 would have used
            if j < kk:
                c_key[c] = kc
                c_root[c] = s
                c_wrr[c] = wrr
                c_wt[c] = c_weight
                c_thr[c, 0], c_thr[c, 1], c_thr[c, 2] = tr, tg, tb
                du, dv = key_pair(kc)  # the child's direction is its own pair, DIM_SELF
                if strat:
                    du, dv = to_cell_of(int64(kk), s_q, s_rem, int64(j), du, dv)
                cx, cy, cz, cos_t = cosine_hemisphere(du, dv, nx, ny, nz)
                c_org[c, 0], c_org[c, 1], c_org[c, 2] = sx, sy, sz
                c_dir[c, 0], c_dir[c, 1], c_dir[c, 2] = cx, cy, cz
                c_pdf[c] = cos_t * INV_PI if nee else 0.0
                if keep_e:
                    c_parent[c] = k0
                    c_e[c, 0], c_e[c, 1], c_e[c, 2] = 0.0, 0.0, 0.0
            if not light:
                continue
            # NEE written out here, not in a helper: numba compiled the helper's early tuple
            # returns into code 2x slower per child (measured)
            u_pick, u_tri = uniform_pair(kc, DIM_LIGHT_PICK)
            lu, lv = uniform_pair(kc, DIM_LIGHT_UV)
            use_area = has_area
            if pick:
                use_area = u_pick < p_area
            if use_area:
                # aimed from the shadow ray's own (offset) origin s: the direction and length of the
                # un-offset point made rays towards a light seen at a grazing angle meet the light's
                # plane early and count as blocked (gap_room 3.9% dark; test_grazing_light)
                lt = uint64(_pick_emitter(emit_cdf, u_tri))
                b1, b2 = triangle_point(lu, lv)
                lx = emitters[lt, 0] + b1 * emitters[lt, 3] + b2 * emitters[lt, 6] - sx
                ly = emitters[lt, 1] + b1 * emitters[lt, 4] + b2 * emitters[lt, 7] - sy
                lz = emitters[lt, 2] + b1 * emitters[lt, 5] + b2 * emitters[lt, 8] - sz
                d2 = lx * lx + ly * ly + lz * lz
                # cosines times the distance d: the tests and the MIS weight need no square root
                cx = lx * nx + ly * ny + lz * nz
                cl = -(lx * emitters[lt, 9] + ly * emitters[lt, 10] + lz * emitters[lt, 11])
                if emitters[lt, 15] > 0.0:  # two-sided
                    cl = abs(cl)
                ok = (cx > 0.0) & (cl > 0.0)
                inv_d = 1.0 / math.sqrt(max(d2, 1e-300))  # finite even where not ok
                tmax = d2 * inv_d - eps - emitters[lt, 16]  # both ends' offsets
                lx, ly, lz = lx * inv_d, ly * inv_d, lz * inv_d
                # power heuristic times the BSDF pdf over the light pdf, w = pl pb / (pl^2 + pb^2),
                # pb = cos_x / pi, pl = area_pdf d^2 / cos_l; times pi^2 d^2 cl^2 above and below
                # (cx = d cos_x, cl = d cos_l): one division, no square root
                ad4 = area_pdf * d2 * d2  # area_pdf d^4
                w_mis = PI * ad4 * cx * cl / (PI * PI * ad4 * ad4 + cx * cx * cl * cl)
                lr, lg, lb = emitters[lt, 12], emitters[lt, 13], emitters[lt, 14]
            else:
                lx, ly, lz = cone_direction(lu, lv, sun_cos, sd_x, sd_y, sd_z)
                cos_x = lx * nx + ly * ny + lz * nz
                ok = cos_x > 0.0
                pb = cos_x * INV_PI
                w_mis = sun_pdf * pb / (sun_pdf * sun_pdf + pb * pb)  # as above, pl = sun_pdf
                lr, lg, lb = sun_r, sun_g, sun_b
                tmax = 1e30
            ok = ok & (tmax > 0.0)
            lr, lg, lb = w_mis * lr, w_mis * lg, w_mis * lb
            sh_val[n_sh, 0], sh_val[n_sh, 1], sh_val[n_sh, 2] = tr * lr, tg * lg, tb * lb
            sh_o[n_sh, 0], sh_o[n_sh, 1], sh_o[n_sh, 2] = sx, sy, sz
            sh_d[n_sh, 0], sh_d[n_sh, 1], sh_d[n_sh, 2] = lx, ly, lz
            sh_t[n_sh] = tmax
            # the NEE's owner: the child (weighted as the child) or, at a roulette vertex, the
            # vertex's own ray k, encoded -(k + 1) (weighted as the vertex, not by 1/q)
            sh_owner[n_sh] = -int64(k0) - 1 if vertex_nee else int64(c)
            n_sh += uint64(ok)  # written always, kept if valid: a branch here was mispredicted
        rays_of_root[s] += int64(kk + (n_sh - sh_first))
        first += kk
    state[0], state[1], state[2] = n, first, n_sh
    return True


@njit(cache=True, nogil=True)
def apply_shadows(n_sh, occluded, sh_owner, sh_val, c_wt, c_root, p_wt, p_root, f_est, keep_e, c_e, p_e):
    """Add the NEE estimate of every shadow ray (of n_sh) that was not blocked, to its owner:
    child row c = sh_owner >= 0 (c_*), or the level's own ray k = -sh_owner - 1 (p_*: a vertex
    where the classic roulette acts). Weighted by the owner's wt into f_est at its root, and
    (keep_e) unweighted into its e."""
    for i in range(n_sh):
        if not occluded[i]:
            c = sh_owner[i]
            if c >= 0:
                w, s = c_wt[c], c_root[c]
                if keep_e:
                    c_e[c, 0] += sh_val[i, 0]
                    c_e[c, 1] += sh_val[i, 1]
                    c_e[c, 2] += sh_val[i, 2]
            else:
                k = -c - 1
                w, s = p_wt[k], p_root[k]
                if keep_e:
                    p_e[k, 0] += sh_val[i, 0]
                    p_e[k, 1] += sh_val[i, 1]
                    p_e[k, 2] += sh_val[i, 2]
            f_est[s, 0] += w * sh_val[i, 0]
            f_est[s, 1] += w * sh_val[i, 1]
            f_est[s, 2] += w * sh_val[i, 2]
