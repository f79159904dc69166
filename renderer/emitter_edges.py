"""What the camera sees of the area emitters' edges, measured apart from the pilot, as floors on the
camera-level statistics the plan uses (V_0 and the pixel value I).

Why: a pixel an emitter's outline crosses has a camera-level variance c (1 - c) E^2 (c: the share
of its area that sees the emitter, E its radiance) carried by the few of its camera samples that
land on the emitter, and a 2-4 sample pilot whose samples in that pixel and its neighbours all
miss the emitter predicts ~0 there. Its N is then 1-30 where thousands are needed, and no later
round recovers it: the verification rounds size a pixel from its neighbours, never from its own
samples (that would bias the image), and cap the second round at 4x the plan. A QA sweep of 10
scenes the defaults were not tuned on (session 28, 48^2, 6 seeds) found 12 of 60 points over
their tolerance, up to 268x (a light smaller than a pixel, pixel_absolute) and 2.7-7.7x
(image_relmse on a lamp's rim), each carried by 1-6 such pixels.

So before the plan, the pixels where an emitting triangle's projected outline passes (and their
8 neighbours; renderer.emitter_edges_kernel, from the geometry alone, no rays) are rendered with
EDGE_SAMPLES camera rays each that see only what they hit first (max_depth 1, no next-event
estimation: the emission, or the sky, straight from the camera), on a random stream of their own.
Their mean m and per-sample variance s^2 floor the pilot's I (and I_low) and V_0: the emission a
pixel shows the camera is part of its value, and its spread over the pixel part of V_0. The
rays see occlusion as the camera does (a light behind a wall adds its outline's pixels to the
pass and nothing to the floors). The floors change N only: the final samples are independent of
them, so the image stays unbiased.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .compiled import CompiledScene
from .emitter_edges_kernel import CROSSED, mark_outlines
from .tasks import Task, merge_rendered
from .tracer import TraceSettings

# camera rays per outline pixel: a light covering 1% of a pixel (a QA scene's, 48^2) is missed by
# all of them with probability 0.99^512 = 0.6% (at 128 it was 28%, and the plan missed it in 3 of 6
# seeds); the outline is a small share of the image (the Cornell box at 128^2: 173 pixels, 4.6 ms)
EDGE_SAMPLES = 512
# ... but at most this many rays per pixel of the image in all: an emitting mesh across the view
# (an emissive heightfield, a wall of small lights) has an outline everywhere, and 512 rays a pixel
# would cost ~40 pilot samples' worth; there each outline pixel gets fewer (at least MIN_SAMPLES),
# the crossed ones first (outline_samples)
IMAGE_RAYS_PER_PIXEL = 16
MIN_SAMPLES = 16
LOW_Z = 3.0  # standard errors below the outline rays' mean that the I floor sits (floors_on)
STREAM_EDGES = 2  # independent of the final (0) and pilot (1) samples of the same indices
TASK_PIXELS = 256  # outline pixels per task (~33k rays: several tasks per core)


@dataclass(frozen=True)
class EdgeMoments:
    """The outline pixels and what their camera rays saw: pixels (k,) int64 flat ids, ascending;
    mean (k,) the scalar (mean RGB) radiance seen first, averaged over the pixel; var (k,) its
    per-sample variance over the pixel; samples: camera rays per pixel, (k,) int64
    (outline_samples), or one int for every pixel; crossed (k,) bool: an
    outline may cross the pixel (the rest are neighbours of such pixels, which no emitter covers
    in part: renderer.emitter_edges_kernel.STEP_PX; None: every pixel may be crossed)."""

    pixels: np.ndarray
    mean: np.ndarray
    var: np.ndarray
    samples: np.ndarray | int
    crossed: np.ndarray | None = None

    def counts(self) -> np.ndarray:
        """(k,) float64 camera rays of each outline pixel."""
        return np.broadcast_to(np.asarray(self.samples, np.float64), self.pixels.shape)


def outline_pixels(scene: CompiledScene) -> np.ndarray:
    """(k,) int64 ascending flat ids of the pixels an emitting triangle's outline crosses, and
    their neighbours (mark_outlines)."""
    return np.flatnonzero(outline_mask(scene)).astype(np.int64)


def outline_mask(scene: CompiledScene) -> np.ndarray:
    """(width * height,) int8: CROSSED where an emitting triangle's outline may cross the pixel,
    NEAR where it crosses a neighbour only, 0 elsewhere (mark_outlines)."""
    cam = scene.camera
    W, H = int(cam.width), int(cam.height)
    mask = np.zeros(W * H, np.int8)
    tris = np.ascontiguousarray(scene.emit_tri, np.int32)
    if tris.size:
        two_sided = np.ascontiguousarray(scene.two_sided[scene.material], np.bool_)
        z_near = max(1e-9 * float(scene.extent), 1e-300)
        f = lambda a: np.ascontiguousarray(a, np.float64)  # noqa: E731
        mark_outlines(f(scene.v0), f(scene.e1), f(scene.e2), f(scene.normal), two_sided, tris,
                      f(cam.position), f(cam.forward), f(cam.right), f(cam.up), float(cam.tan_half_h),
                      float(cam.tan_half_v), W, H, z_near, mask)
    return mask


def edge_moments(scene: CompiledScene, seed: int, threads: int | None = None,
                 samples: int = EDGE_SAMPLES) -> EdgeMoments | None:
    """The outline pixels' moments (module docstring), or None where the scene has no emitter
    outline in view. The same bytes on any thread count (tasks merge in order)."""
    mask = outline_mask(scene)
    px = np.flatnonzero(mask).astype(np.int64)
    if px.size == 0:
        return None
    n = int(scene.camera.width) * int(scene.camera.height)
    crossed = mask[px] == CROSSED
    counts = outline_samples(crossed, n, samples)
    tasks = [Task(px[a:a + TASK_PIXELS], np.zeros(min(TASK_PIXELS, px.size - a), np.int64),
                  counts[a:a + TASK_PIXELS], None, stream=STREAM_EDGES)
             for a in range(0, px.size, TASK_PIXELS)]
    sums, _ = merge_rendered(scene, tasks, seed, px.size, TraceSettings(max_depth=1, nee=False), threads,
                             rows=px)
    return EdgeMoments(pixels=px, mean=np.maximum(sums.mean, 0.0), var=np.maximum(sums.variance(), 0.0),
                       samples=counts, crossed=crossed)


def outline_samples(crossed: np.ndarray, n: int, samples: int = EDGE_SAMPLES) -> np.ndarray:
    """(k,) int64 camera rays of each of the k outline pixels (crossed (k,) bool: an outline may
    cross it, EdgeMoments.crossed) in an image of n pixels: `samples` each where
    IMAGE_RAYS_PER_PIXEL * n rays hold them all; else the crossed ones first, equal shares of
    what MIN_SAMPLES for each of the others leaves (at most `samples`), and the others the rest,
    at least MIN_SAMPLES. Why: a pixel no outline crosses is wholly on a light or off it (but for
    an occluder's edge in front of one), which a few rays tell, while a crossed one may hold a
    sliver of a light that only many find: at an equal share (152 rays a pixel) a QA scene's 25
    lights at 48^2 (bench/untuned_scenes.py, image_relmse 0.101, 24 seeds) came out at 1.47x its
    target, carried by a pixel whose light the rays missed in some seeds."""
    crossed = np.asarray(crossed, np.bool_)
    k, k_crossed = crossed.size, int(np.count_nonzero(crossed))
    budget = IMAGE_RAYS_PER_PIXEL * n
    floor = min(samples, MIN_SAMPLES)
    if k == 0 or k * samples <= budget:
        return np.full(k, samples, np.int64)
    first = min(samples, max(floor, (budget - (k - k_crossed) * floor) // max(k_crossed, 1)))
    rest = min(samples, max(floor, (budget - k_crossed * first) // max(k - k_crossed, 1)))
    return np.where(crossed, first, rest).astype(np.int64)


def floors_on(edges: EdgeMoments | None, n: int,
              cell: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(V_0 floor, I floor, the floors' degrees of freedom), each (n,) on the plan's grid of
    n cells: pixels (cell None), or the sparse round's blocks, cell (width * height,) int64 the
    block of every pixel, a block taking the largest of its pixels' (its plan is every one of its
    pixels' plan). None without edges.

    The I floor is the mean less LOW_Z standard errors of it (at least 0): I_low is a low bound
    on which a relative target rests, and a mean read high loosens that target by its square
    (a review: a wall of 3600 lights, its outline pass capped at 16 rays a pixel, pixel_relative
    0.2: mean (error / target)^2 1.06-1.68 on the 90-120 pixels whose floor came out high)."""
    if edges is None:
        return None
    at = edges.pixels if cell is None else np.asarray(cell, np.int64)[edges.pixels]
    k = edges.counts()
    low = np.maximum(edges.mean - LOW_Z * np.sqrt(edges.var / np.maximum(k, 1.0)), 0.0)
    v, m = np.zeros(n), np.zeros(n)
    np.maximum.at(v, at, edges.var)
    np.maximum.at(m, at, low)
    # a cell's floor rests on the fewest rays among its outline pixels
    nu = np.full(n, np.inf)
    np.minimum.at(nu, at, k - 1.0)
    return v, m, np.where(np.isinf(nu), 0.0, nu)


def outline_cells(edges: EdgeMoments | None, n: int,
                  cell: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """(quiet, seen), (n,) bool each on the plan's grid of n cells (cell as in floors_on): seen,
    the cells some of whose outline rays saw emission (or the sky); quiet, the cells all of whose
    outline pixels are ones no outline crosses (EdgeMoments.crossed) and whose rays saw nothing
    there: no emitter's projection covers part of them (an occluder's edge in front of a light
    can still leave a sliver of it in view, which those rays miss as they would a crossed
    pixel's, below), so their pooled camera-level statistics leave the seen cells out
    (renderer.pilot.level_stats). A crossed pixel whose rays saw nothing is not quiet:
    512 rays miss a light covering 0.5% of it 8% of the time, and then the pooling's borrowing is
    what sizes it (a QA scene's 25 small lights, pixel_relative: mean (error / target)^2 5.9 on
    the lit pixels where such pixels counted as quiet, 0.17 without). None without edges."""
    if edges is None:
        return None
    at = edges.pixels if cell is None else np.asarray(cell, np.int64)[edges.pixels]
    saw = (edges.mean > 0) | (edges.var > 0)
    crossed = np.ones(at.shape, np.bool_) if edges.crossed is None else edges.crossed
    seen, loud = np.zeros(n, np.bool_), np.zeros(n, np.bool_)
    seen[at[saw]] = True
    loud[at[saw | crossed]] = True
    quiet = np.zeros(n, np.bool_)
    quiet[at] = True
    return quiet & ~loud, seen
