"""Embree's 8-ray packet queries, called from numba: the fast backend of `renderer.accel`.

embreex binds only Embree's one-ray calls and traces one ray at a time in a compiled loop. The
libembree4 it bundles also exports the packet calls (rtcIntersect8, rtcOccluded8); numba kernels
here fill 8-wide SoA packets from the tracer's (n,3) arrays and call them by symbol name (resolved
by the JIT against the library loaded below, so `cache=True` holds across processes). Measured on
the Cornell box, one thread, same rays, same primitive ids: camera rays 11.7 -> 22 Mrays/s,
incoherent rays 8.8 -> 10.9, shadow rays 11.2 -> 16.6 (16-wide packets were no faster than 8).
Also tried on the tracer's own rays, one thread, no gain (session 9): 4-wide packets and
rtcIntersect1 (slower), the COHERENT query flag, flush-to-zero / denormals-are-zero in MXCSR
(which Embree's verbose start-up asks for), the Cornell box's 36 triangles as 18 Embree quads
(0.75-1.15x by level), and rays bucketed by direction octant and origin cell before the packets
are filled (the bucketing cost more than it saved). Filling and reading the packets is ~7 ns of
the 50-100 ns a ray costs; Embree itself is the rest.

The scene is built through ctypes with the same settings embreex uses here (robust off, one
triangle mesh, vertex i of triangle t at 3t + i), so primitive ids are triangle indices.
"""
from __future__ import annotations

import ctypes
import glob
import os
import threading

import numpy as np

# enum values of embree4/rtcore_*.h
_GEOMETRY_TRIANGLE, _BUFFER_INDEX, _BUFFER_VERTEX, _FORMAT_UINT3, _FORMAT_FLOAT3 = 0, 0, 1, 0x5003, 0x9003


def _library_path() -> str | None:
    try:
        import embreex
    except ImportError:
        return None
    found = sorted(glob.glob(os.path.join(os.path.dirname(embreex.__file__), os.pardir, "embreex.libs", "libembree4*")))
    return found[0] if found else None


def _load():
    """(ctypes library, None) or (None, why it is unavailable)."""
    path = _library_path()
    if path is None:
        return None, "embreex's bundled libembree4 was not found"
    try:
        import llvmlite.binding as llvm
        llvm.load_library_permanently(path)  # lets the numba kernels below resolve rtc* by name
        lib = ctypes.CDLL(path)
    except OSError as e:
        return None, f"libembree4 did not load: {e}"
    vp, sz = ctypes.c_void_p, ctypes.c_size_t
    for name, res, args in (("rtcNewDevice", vp, [ctypes.c_char_p]), ("rtcGetDeviceError", ctypes.c_int, [vp]),
                            ("rtcNewScene", vp, [vp]),
                            ("rtcReleaseScene", None, [vp]), ("rtcCommitScene", None, [vp]),
                            ("rtcNewGeometry", vp, [vp, ctypes.c_int]), ("rtcCommitGeometry", None, [vp]),
                            ("rtcAttachGeometry", ctypes.c_uint, [vp, vp]), ("rtcReleaseGeometry", None, [vp]),
                            ("rtcSetNewGeometryBuffer", vp, [vp, ctypes.c_int, ctypes.c_uint, ctypes.c_int, sz, sz])):
        f = getattr(lib, name)
        f.restype, f.argtypes = res, args
    return lib, None


_lib, UNAVAILABLE = _load()  # UNAVAILABLE: None, or why the packet backend cannot be used
_device = None
_device_lock = threading.Lock()


def _get_device():
    global _device
    with _device_lock:
        if _device is None:
            _device = _lib.rtcNewDevice(b"")
            if not _device:
                raise RuntimeError("rtcNewDevice failed")
        return _device


class PacketScene:
    """One committed Embree scene of triangles (T,3,3) f32; `handle` goes to the kernels."""

    def __init__(self, triangles: np.ndarray):
        if _lib is None:
            raise RuntimeError(UNAVAILABLE)
        tri = np.ascontiguousarray(triangles, np.float32).reshape(-1, 3)
        T = tri.shape[0] // 3
        dev = _get_device()
        self._scene = _lib.rtcNewScene(dev)
        if T:  # an empty scene has no geometry at all (every ray misses), not an empty buffer
            self._attach(dev, tri, T)
        _lib.rtcCommitScene(self._scene)  # builds the BVH now, once
        err = _lib.rtcGetDeviceError(dev)
        if err:
            raise RuntimeError(f"Embree error {err} while building a scene of {T} triangles")
        self.handle = int(self._scene)

    def _attach(self, dev, tri: np.ndarray, T: int) -> None:
        """One triangle mesh: vertices (3T,3) f32 as given, triangle t = vertices 3t, 3t+1, 3t+2."""
        geom = _lib.rtcNewGeometry(dev, _GEOMETRY_TRIANGLE)
        vb = _lib.rtcSetNewGeometryBuffer(geom, _BUFFER_VERTEX, 0, _FORMAT_FLOAT3, 12, 3 * T)
        ib = _lib.rtcSetNewGeometryBuffer(geom, _BUFFER_INDEX, 0, _FORMAT_UINT3, 12, T)
        if not vb or not ib:
            _lib.rtcReleaseGeometry(geom)
            raise RuntimeError(f"Embree could not allocate buffers for {T} triangles")
        ctypes.memmove(vb, tri.ctypes.data, tri.nbytes)
        # the index array must outlive the copy: `np.arange(...).ctypes.data` alone freed it
        # before memmove read it, and the allocator's free-list pointers overwrote the first
        # indices, so triangles 0-2 were dropped from the BVH in some processes and not others
        # (a farm render then differed from a local one on the low mountain's corner)
        indices = np.arange(3 * T, dtype=np.uint32)
        ctypes.memmove(ib, indices.ctypes.data, indices.nbytes)
        _lib.rtcCommitGeometry(geom)
        _lib.rtcAttachGeometry(self._scene, geom)
        _lib.rtcReleaseGeometry(geom)

    def __del__(self):
        if getattr(self, "_scene", None) and _lib is not None:
            _lib.rtcReleaseScene(self._scene)
            self._scene = None


if _lib is not None:
    from .embree_kernels import intersect_packets, occluded_packets  # noqa: E402  (needs the library loaded)
else:  # pragma: no cover - only without embreex's library
    intersect_packets = occluded_packets = None
