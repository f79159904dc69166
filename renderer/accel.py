"""Ray queries against a scene's triangles: one accelerator per scene per process, cached by the
scene's content hash.

Three backends behind one interface, the same primitive ids from all (up to rays through an edge
or a corner, which float32 arithmetic may give to either triangle). None lets a ray through an
edge that two triangles share from a shared first vertex (a quad's diagonal as renderer.geometry
builds quads; the brute force also orders a mesh's face pairs so); elsewhere, both round each
triangle's edge tests on their own, and a ray aimed exactly at an edge can pass between
(bench/watertight.py: 4-6% of those at the low mountain's cells' sides on Embree):
- "packets" (Embree's default): `renderer.embree_packets`, Embree's 8-ray packet calls made from
  numba kernels, on the libembree4 that embreex bundles (1.2-1.9x embreex's rays/s, shared/notes
  and bench/tracer_speed.py);
- "embreex": embreex's `EmbreeScene.run`, one ray at a time in a compiled loop; the fallback when
  the bundled library cannot be loaded, and the baseline the packet backend is measured against;
- "brute": every triangle tested against every ray, vectorised over rays
  (`renderer.brute_kernels`): for scenes of at most BRUTE_MAX_TRIANGLES, where it is 1.2-2.5x
  faster than Embree (the Cornell and radiosity boxes, gap_room; `backend_for`).
All release the GIL, so threads of one process share an accelerator and trace concurrently. Rays
start at distance 0 (no tnear): callers offset origins.
"""
from __future__ import annotations

import threading
from collections import OrderedDict

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from . import embree_packets
from .brute_kernels import intersect_all, occluded_all, triangle_rows
from .compiled import CompiledScene

if embree_packets.UNAVAILABLE is None:  # its kernels call Embree's packets by symbol
    from . import wavefront_kernels
else:  # pragma: no cover - only without embreex's library
    wavefront_kernels = None

CACHE_SIZE = 4  # scenes kept per process; a worker usually serves one or two jobs at a time
DEFAULT_BACKEND = "packets" if embree_packets.UNAVAILABLE is None else "embreex"  # Embree's
BACKENDS = ("packets", "embreex", "brute")
# Scenes up to this many triangles are traced by testing them all (renderer.brute_kernels: ~1 ns
# a triangle a ray, vectorised): measured per ray against Embree's packets, 36 triangles 36-45 ns
# against 80-115, 56 triangles 65-68 against 92; Embree's cost grows with log T, the brute
# force's with T, so past ~80 triangles Embree wins. 64 keeps a margin.
BRUTE_MAX_TRIANGLES = 64
_NO_ROWS = triangle_rows(np.zeros((0, 3, 3), np.float32))  # the brute-force rows argument where Embree is called


def backend_for(triangles: int) -> str:
    """The faster backend for a scene of this many triangles."""
    return "brute" if triangles <= BRUTE_MAX_TRIANGLES else DEFAULT_BACKEND


class Accel:
    """Closest-hit and occlusion queries against one scene's triangles (T,3,3) f32, by one of
    BACKENDS (get_accel picks it with backend_for)."""

    def __init__(self, vertices_f32: np.ndarray, backend: str = DEFAULT_BACKEND):
        if backend not in BACKENDS:
            raise ValueError(f"unknown accel backend {backend!r} ({', '.join(BACKENDS)})")
        self.backend = backend
        if backend == "brute":
            self._rows = triangle_rows(vertices_f32)
            return
        if backend == "packets":
            self._packets = embree_packets.PacketScene(vertices_f32)
            return
        # robust=False: 1.26-1.48x faster (shared/notes). Its cracks (module docstring) let
        # 0.11 per million closest-hit queries and 0.02/M shadow rays of uniform low-mountain
        # renders through (10 x 256^2 x 256 spp against robust on, same rays): the image's mean
        # moved 1e-7, 100x under one such render's noise; not worth the robust mode's time.
        self._scene = rtcore_scene.EmbreeScene(robust=False)
        TriangleMesh(self._scene, np.ascontiguousarray(vertices_f32, np.float32))
        # The BVH is built on the first run(); build it now so the cost is paid once, up front.
        self._scene.run(np.zeros((1, 3), np.float32), np.array([[0, 0, 1]], np.float32))

    def kernel_handle(self) -> tuple[int, int, np.ndarray] | None:
        """(backend code, Embree scene handle, brute-force rows) for the numba kernels that call
        this accelerator themselves (renderer.wavefront_kernels), or None for embreex, which
        numba cannot call."""
        if wavefront_kernels is None:
            return None
        if self.backend == "packets":
            return wavefront_kernels.BACKEND_PACKETS, self._packets.handle, _NO_ROWS
        if self.backend == "brute":
            return wavefront_kernels.BACKEND_BRUTE, 0, self._rows
        return None

    def intersect(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """origins, dirs (n,3) f32 -> primitive ids (n,) i32 (-1 = miss).

        Only ids: the kernels recompute the distance to the hit triangle's plane in float64.
        """
        n = origins.shape[0]
        if n == 0:
            return np.zeros(0, np.int32)
        if self.backend == "brute":
            out = np.empty(n, np.int32)
            intersect_all(self._rows, origins, dirs, out)
            return out
        if self.backend == "packets":
            out = np.empty(n, np.int32)
            embree_packets.intersect_packets(self._packets.handle, origins, dirs, out)
            return out
        return np.asarray(self._scene.run(origins, dirs), np.int32)

    def occluded(self, origins: np.ndarray, dirs: np.ndarray, tmax: np.ndarray) -> np.ndarray:
        """(n,) bool: something lies between origin and origin + tmax * dir. tmax (n,) f32 is
        handed to Embree as is (no copy) and may be overwritten."""
        n = origins.shape[0]
        if n == 0:
            return np.zeros(0, np.bool_)
        if self.backend == "brute":
            out = np.empty(n, np.bool_)
            occluded_all(self._rows, origins, dirs, tmax, out)
            return out
        if self.backend == "packets":
            out = np.empty(n, np.bool_)
            embree_packets.occluded_packets(self._packets.handle, origins, dirs, tmax, out)
            return out
        res = self._scene.run(origins, dirs, dists=np.asarray(tmax, np.float32), query="OCCLUDED")
        return np.asarray(res) != -1


_cache: OrderedDict[str, Accel] = OrderedDict()
_lock = threading.Lock()


def get_accel(scene: CompiledScene) -> Accel:
    """The process's Accel for this scene, built on first use."""
    with _lock:
        acc = _cache.get(scene.content_hash)
        if acc is not None:
            _cache.move_to_end(scene.content_hash)
            return acc
        acc = Accel(scene.vertices_f32, backend_for(scene.vertices_f32.shape[0]))
        _cache[scene.content_hash] = acc
        while len(_cache) > CACHE_SIZE:
            _cache.popitem(last=False)
        return acc
