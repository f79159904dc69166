"""Numba kernels that trace (n,3) ray arrays through Embree's 8-ray packet calls.

Imported by `renderer.embree_packets` once libembree4 is loaded into the process (the calls are
resolved by symbol name). A packet is RTCRayHit8 / RTCRay8 in structure-of-arrays layout, 4-byte
words: org_x 0, org_y 8, org_z 16, tnear 24, dir_x 32, dir_y 40, dir_z 48, time 56, tfar 64,
mask 72, id 80, flags 88; hit: Ng 96-119, u 120, v 128, primID 136, geomID 144, instID 152
(instPrimID 160); the int[8] valid mask follows at word 192. Each call aligns its own packet to
64 bytes (Embree loads lanes with aligned vector loads).
"""
from __future__ import annotations

import numpy as np
from numba import njit, types

_isect8 = types.ExternalFunction("rtcIntersect8", types.void(types.intp, types.intp, types.intp, types.intp))
_occl8 = types.ExternalFunction("rtcOccluded8", types.void(types.intp, types.intp, types.intp, types.intp))

_VALID = 192  # word offset of the valid mask: RTCRayHit8 is 12 + 12 fields of 8 lanes
_INVALID_ID = np.uint32(0xFFFFFFFF)  # RTC_INVALID_GEOMETRY_ID
_FAR = 1e37  # tfar of a closest-hit query (embreex's value, so a miss reads as it did)


@njit(cache=True, inline="always")
def _packet_buffer():
    """(f32 view, u32 view, i32 view, address) of a zeroed, 64-byte aligned packet + valid mask."""
    buf = np.zeros(_VALID + 8 + 16, np.float32)
    off = ((64 - buf.ctypes.data % 64) % 64) // 4
    f = buf[off:off + _VALID + 8]
    return f, f.view(np.uint32), f.view(np.int32), f.ctypes.data


@njit(cache=True, inline="always")
def _fill_rays(f, u, iv, org, d, s, m):
    """Lanes 0..m-1 get rays s..s+m-1 (tnear 0, all mask bits); the rest are switched off."""
    for j in range(8):
        if j < m:
            i = s + j
            f[j], f[8 + j], f[16 + j] = org[i, 0], org[i, 1], org[i, 2]
            f[32 + j], f[40 + j], f[48 + j] = d[i, 0], d[i, 1], d[i, 2]
            f[24 + j] = 0.0
            f[56 + j] = 0.0
            u[72 + j] = _INVALID_ID
            u[80 + j] = 0
            u[88 + j] = 0
            iv[_VALID + j] = -1
        else:
            iv[_VALID + j] = 0


@njit(cache=True, nogil=True)
def intersect_packets(scene, org, d, out):
    """Closest hit of n rays: org, d (n,3) f32 -> out (n,) i32 primitive id, -1 on a miss."""
    f, u, iv, base = _packet_buffer()
    n = org.shape[0]
    for s in range(0, n, 8):
        m = min(8, n - s)
        _fill_rays(f, u, iv, org, d, s, m)
        for j in range(8):
            f[64 + j] = _FAR
            u[144 + j] = _INVALID_ID  # hit.geomID, Embree 4 wants it preset
            u[152 + j] = _INVALID_ID  # hit.instID[0]
        _isect8(base + 4 * _VALID, scene, base, 0)
        for j in range(m):
            out[s + j] = iv[136 + j] if u[144 + j] != _INVALID_ID else -1


@njit(cache=True, nogil=True)
def occluded_packets(scene, org, d, tmax, out):
    """Occlusion of n segments: org, d (n,3) f32, tmax (n,) f32 -> out (n,) bool, True where
    something lies between org and org + tmax * d (Embree sets tfar to -inf there; a segment
    with tmax < 0 is not traced and counts as free)."""
    f, u, iv, base = _packet_buffer()
    n = org.shape[0]
    for s in range(0, n, 8):
        m = min(8, n - s)
        _fill_rays(f, u, iv, org, d, s, m)
        for j in range(m):
            f[64 + j] = tmax[s + j]
        _occl8(base + 4 * _VALID, scene, base, 0)
        for j in range(m):
            out[s + j] = f[64 + j] == -np.inf  # not `< 0`: a lane Embree skips keeps its tmax
