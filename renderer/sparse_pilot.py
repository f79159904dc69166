"""The sparse first pilot round: two camera samples per block of b x b pixels, the plan made on
the grid of blocks and copied to the blocks' pixels.

Where the final stage is small, the pilot is a large share of the job: at relMSE 1e-3 the low
mountain's 2-sample pilot took 20% of tolfarm's time and its scheduling another 21% (docs/report.md,
session 16), Cornell 512^2 at 0.01 spent 0.4 s of 2.2 s on the pilot and 0.3 s on scheduling. The
sparse round takes sample 0 of two pixels in every block (`sampled_pixels`: the top-left one and
the one half a block down and right of it; with 2 x 2 blocks, the pixels with x + y even), so it
traces 1 / b^2 of the 2-sample pilot's camera samples; b is 2, or larger on an image of 512 px a
side or more (`block_size`). A block's two samples are its pilot: its sums pool its pixels'
(`to_blocks`), the level statistics and the plan are made on the (ceil(W / b), ceil(H / b)) grid
of blocks, as for an image of that size (the pooling windows count blocks), and every pixel takes
its block's rates and N (`plan_to_pixels`); the second final round (renderer.reallocate) then
sizes each pixel from the final samples around it. Scheduling works on one entry per block too.

A block plan is coarser: its V_0 spans the block, and its rates and first-round N are the
block's. Where the final stage dwarfs the pilot that costs more than the pilot it saves (Cornell
128^2 at 1e-3: 6% more final rays), so after the sparse round renderer.pilot_rounds.after_sparse completes
it to the plain pilot (samples count_p .. of every pixel: the same samples as a pilot that was
plain from the start, since each sample is a pure function of its pixel and index) unless the
final stage is predicted to cost at most JobSettings.sparse_cost_ratio times that pilot. Used
for image_relmse jobs in two rounds (renderer.pilot_rounds.small_first_pilot) on images of at least
MIN_SIDE pixels a side.

The camera level's variance V_0 is the one statistic two samples a block cannot give: it is the
small difference of two noisy second moments (V_0 = S_0 - p_1 S_1 / m_1, on the low mountain ~10%
of S_0 away from edges), and a block's estimate scattered over a factor ~5 (log sd 1.6 against a
64-sample pilot's). Pooled over the 3 x 3 blocks around it, as a plain pilot's is, it still
cost the low mountain's final stage (relMSE 1e-3) ~33% more rays x error than the same pipeline
with a 64-sample pilot's V_0 swapped in; wider windows cross the edges where V_0 jumps. So a plan
on the blocks pools V_0 within the block's class (`corner_classes`, from the geometry alone: one
camera ray through each block corner): blocks whose corners see the same material on one smooth
surface pool with their class over wide windows, blocks an edge crosses (a silhouette, a material
boundary, a crease, a depth jump) with the edge blocks of the same materials (renderer.pilot,
PilotSettings.class_window). It changes N and the rates only, from the pilot and the geometry.

Unbiased by construction as every pilot is: no pilot sample enters the image.
"""
from __future__ import annotations

import functools
from dataclasses import fields, replace

import numpy as np

from .accum import PilotSums, SampleSums
from .accum_kernels import add_rows_at, add_tree_rows_at, pool_blocks
from .block_classes_kernel import corner_edges, corner_rays
from .camera import image_directions
from .budget import Plan
from .pilot import PLAIN_CLASS

BLOCK = 2  # pixels per side of a block of the sparse round's grid, at least
# ... and larger on a large image, so that a block spans the same share of the view: a power of
# two keeping at least this many blocks per side. Measured (image_relmse, /tmp A/B, medians of
# 2-6; total time and final rays, blocks of 2 -> 4 -> 8 pixels): Cornell 256^2 at 0.01
# 454 / 374 ms, 8.42 / 8.64 M rays; 512^2 1.50 / 1.34 s, 32.3 / 32.7 M (8: 33.5 M); 1024^2 (2 /
# 8) 7.01 / 5.80 s, 126.7 / 128.8 M; but the low mountain at 128^2 (blocks of 4: a 32-block
# grid) 0.54 -> 0.72 M final rays, and at 256^2 1.90 / 2.13 / 2.63 M: a grid of 64 blocks a
# side already lost up to 12% of the final rays, so this keeps 128.
GRID_SIDE = 128
# Smallest image side (pixels) the sparse round is used on: the pooling windows of
# renderer.pilot (5 x 5 blocks) would span a sixth of a grid smaller than 32 x 32 blocks, and a
# small image's pilot costs little anyway.
MIN_SIDE = 64


def applies(width: int, height: int) -> bool:
    """Whether an image of this size is large enough for the sparse round (MIN_SIDE)."""
    return min(width, height) >= MIN_SIDE


def block_size(width: int, height: int) -> int:
    """Pixels per side of the blocks of a width x height image's sparse round: BLOCK, or the
    largest power of two that leaves GRID_SIDE blocks a side (2 up to 511 px, 4 from 512, 8
    from 1024)."""
    b = BLOCK
    while 2 * b * GRID_SIDE <= min(width, height):
        b *= 2
    return b


def grid(width: int, height: int) -> tuple[int, int]:
    """(columns, rows) of the block grid."""
    b = block_size(width, height)
    return -(-width // b), -(-height // b)


def block_of(width: int, height: int, pixels: np.ndarray | None = None) -> np.ndarray:
    """int64 block of each of `pixels` (flat ids), y // b * columns + x // b; of every pixel,
    (width * height,), read-only, where pixels is None."""
    if pixels is None:
        return _every_block(width, height)
    b = block_size(width, height)
    y, x = np.divmod(np.asarray(pixels, np.int64), width)
    return (y // b) * grid(width, height)[0] + x // b


# A job asks for these pure functions of the image size 4-5 times (the pilot's cut, its merge,
# the check, the schedule's blocks): made once per size (cProfile put them at ~0.5 ms of the low
# mountain's ~24 ms job at 128^2, but it inflates small calls: whole jobs moved within the noise)
@functools.lru_cache(maxsize=4)
def _every_block(width: int, height: int) -> np.ndarray:
    b = block_size(width, height)
    rows = (np.arange(height, dtype=np.int64) // b) * grid(width, height)[0]
    out = (rows[:, None] + np.arange(width, dtype=np.int64)[None, :] // b).ravel()
    out.flags.writeable = False
    return out


@functools.lru_cache(maxsize=4)
def sampled_pixels(width: int, height: int) -> np.ndarray:
    """(m,) int64, ascending, read-only: the pixels the sparse round samples, in each block the
    top-left pixel and the one half a block down and right of it (2 x 2 blocks: x + y even),
    made from the blocks alone (two per block), not by a pass over every pixel; once per size
    (_every_block: why)."""
    b = block_size(width, height)
    h = max(b // 2, 1)
    ids = [(np.arange(y0, height, b, dtype=np.int64)[:, None] * width
            + np.arange(x0, width, b, dtype=np.int64)[None, :]).ravel() for y0, x0 in ((0, 0), (h, h))]
    out = np.sort(np.concatenate(ids))
    out.flags.writeable = False
    return out


def is_compact(samples: SampleSums, n_pixels: int) -> bool:
    """Whether merged pilot sums are the sparse round's compact ones: one row per sampled pixel
    (sampled_pixels' order), fewer rows than the image's n_pixels. The local render merges the
    round into these (`compact_rows`): image-order sums of a 2048^2 image are ~1 GB that the
    round barely fills, yet each page it touches is zeroed (numpy asks for huge pages), and on
    this VM fresh memory made the round take 2.2-3.5 s of a fresh process' first jobs for 0.58 M
    rays (0.2 s once memory was warm)."""
    return samples.count.size < n_pixels


def is_sparse(samples: SampleSums, n_pixels: int) -> bool:
    """Whether a merged pilot of an n_pixels image is the sparse round alone: its compact sums
    (is_compact), or image-order sums in which some pixel has no sample (every round of the
    plain pilot covers every pixel)."""
    n = samples.count.size
    return is_compact(samples, n_pixels) or (n > 0 and int(samples.count.min()) == 0)


def rows_of(samples: SampleSums, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """(pixels, rows), (m,) int64 each: the sparse round's sampled pixels (ascending flat ids)
    and the rows of its merged sums that hold them: 0 .. m - 1 of compact sums, the pixels
    themselves of image-order ones (the farm merges the round in image order)."""
    pixels = sampled_pixels(width, height)
    compact = is_compact(samples, width * height)
    return pixels, (np.arange(pixels.size, dtype=np.int64) if compact else pixels)


def compact_rows(pixels: np.ndarray, task_pixels: np.ndarray) -> np.ndarray:
    """(k,) int64 rows of compact sums (rows hold `pixels`, ascending) of a task's pixels,
    which must be among them."""
    rows = np.searchsorted(pixels, task_pixels)
    if not np.array_equal(pixels[np.minimum(rows, max(pixels.size - 1, 0))], task_pixels):
        raise ValueError("a task's pixels are not all rows of the compact sums it merges into")
    return rows


def expand(samples: SampleSums, tree: PilotSums | None, pixels: np.ndarray,
           n_pixels: int) -> tuple[SampleSums, PilotSums | None]:
    """Compact sums (rows holding `pixels`) as image-order sums of n_pixels rows, zeros elsewhere:
    the bytes merging the same results into image-order sums gives, as a merge into a zero row
    yields the merged values exactly. For a round completing the sparse one (after_sparse)."""
    out = SampleSums.zeros(n_pixels)
    for f in fields(SampleSums):
        getattr(out, f.name)[pixels] = getattr(samples, f.name)
    if tree is None:
        return out, None
    whole = PilotSums.zeros(n_pixels, tree.levels)
    for f in fields(PilotSums):
        getattr(whole, f.name)[pixels] = getattr(tree, f.name)
    return out, whole


def _add(owner: np.ndarray, rows: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """(n, ...) sums of values[rows] ((len, ...) rows of it, int64) over owner (m,) int64 in [0, n)."""
    out = np.zeros((n,) + values.shape[1:], values.dtype)
    add_rows_at(owner, rows, out.reshape(n, -1), np.ascontiguousarray(values).reshape(values.shape[0], -1))
    return out


def to_blocks(samples: SampleSums, pilot: PilotSums | None, width: int, height: int,
              rgb: bool = True, pixels: np.ndarray | None = None,
              rows: np.ndarray | None = None) -> tuple[SampleSums, PilotSums | None]:
    """The blocks' sums (grid order): each block's pixels pooled, the scalar's mean and M2 by the
    parallel formula M2 = sum_p (M2_p + n_p (mean_p - mean)^2), the rest added (counts exactly,
    as int64). samples, pilot: the merged pilot (pilot may be None), in image order unless `rows`
    says where. rgb=False leaves the per-channel sums at 0 (the scalar's are all the plan and
    renderer.pilot_rounds.final_rays_estimate read; each (n, 3) sum takes ~6 ms at 1024^2). pixels
    (ascending flat ids): the only pixels that hold samples, if known (sampled_pixels after the
    sparse round alone): the others add nothing, and gathering these few skips passes over the
    whole image (at 2048^2 these took ~1 s of the pilot's 2.7-4.3 s); the same bytes, as each
    block adds its pixels in order. rows: the rows of samples and pilot holding those pixels
    (rows_of; default the pixels themselves, image order)."""
    pixels = (np.arange(width * height, dtype=np.int64) if pixels is None
              else np.ascontiguousarray(pixels, np.int64))
    rows = pixels if rows is None else np.ascontiguousarray(rows, np.int64)
    owner = block_of(width, height).take(pixels)  # (the cached map: block_of's arithmetic took ~50 us)
    cols, rows_ = grid(width, height)
    n = cols * rows_
    blocks = SampleSums.zeros(n)
    pool_blocks(owner, rows, *(np.ascontiguousarray(getattr(samples, f), t) for f, t in
                               (("count", np.int64), ("mean", np.float64), ("m2", np.float64), ("rays", np.int64))),
                blocks.count, blocks.mean, blocks.m2, blocks.rays)
    if rgb:
        for name in ("sum_rgb", "sum2_rgb", "odd_sum_rgb", "odd_sum2_rgb", "odd_count"):
            setattr(blocks, name, _add(owner, rows, getattr(samples, name), n))
    if pilot is None:
        return blocks, None
    tree = PilotSums.zeros(n, pilot.levels)
    names = [f.name for f in fields(pilot)]
    same = lambda a, b: a.dtype == b.dtype and a.shape[1:] == b.shape[1:]  # noqa: E731
    if not all(same(getattr(pilot, k), getattr(tree, k)) for k in names):
        # (not zeros()' own dtypes and widths: each array apart, in its dtype)
        return blocks, PilotSums(**{k: _add(owner, rows, getattr(pilot, k), n) for k in names})
    # (in one kernel pass; the same additions in the same order as _add's)
    add_tree_rows_at(owner, rows, *(np.ascontiguousarray(getattr(pilot, k)) for k in names),
                     *(getattr(tree, k) for k in names))
    return blocks, tree


def plan_to_pixels(plan: Plan, width: int, height: int) -> Plan:
    """The block plan on every pixel: each pixel its block's rates, N, targets and predictions;
    total_rays is the pixels' sum (four times the blocks' where the image is even). The clamp
    counts (n_at_min, n_at_max, n_reoptimised, rate_clamps) stay counts of blocks."""
    owner = block_of(width, height)
    # take, not plan.rates[owner]: numpy's fancy index of an (n, L) array's rows went row by row,
    # 0.14 ms of the low mountain's ~3.5 ms schedule at 128^2 (take: ~0.01 ms; the same values)
    spread = {f.name: getattr(plan, f.name).take(owner, axis=0) for f in fields(plan)
              if isinstance(getattr(plan, f.name), np.ndarray)}
    return replace(plan, **spread, total_rays=float(np.sum(spread["N"] * spread["cost_sample"])))


# A block's corners are on one smooth surface (corner_classes) while their normals differ by less
# than this angle (cosine) and their distances from the camera by less than this ratio
CREASE_COS = 0.9
DEPTH_RATIO = 1.3


def corner_classes(scene, width: int, height: int) -> np.ndarray:
    """(columns * rows,) int64, grid order: the class of each block of the sparse round's grid, from
    one camera ray through each block corner (no jitter, no random numbers: a function of the
    scene's geometry and camera alone). A block whose four corners see the same material (or all
    the sky) with normals within CREASE_COS and distances within DEPTH_RATIO of each other is of
    class material + 1 (0: the sky); any other block an edge crosses, of class -1 - the id of the
    set of materials its corners see (the sky one of them), so that a light's outline pools with
    the light's outline, not with a box's edges. A straight edge through a block separates at
    least one of its corners from another."""
    from .accel import get_accel  # noqa: PLC0415  (Embree: only where a sparse plan is made)

    cam = scene.camera
    cols, rows = grid(width, height)
    k = (rows + 1) * (cols + 1)
    origins, dirs = np.empty((k, 3), np.float32), np.empty((k, 3), np.float32)
    pos = np.asarray(cam.position, np.float64)
    corner_rays(pos, *(np.asarray(v, np.float64) for v in (cam.forward, cam.right, cam.up)),
                float(cam.tan_half_h), float(cam.tan_half_v), int(width), int(height),
                block_size(width, height), cols, rows, origins, dirs)
    prim = np.ascontiguousarray(get_accel(scene).intersect(origins, dirs), np.int32)
    edge, first = np.empty((rows, cols), np.bool_), np.empty((rows, cols), np.int64)
    key = np.empty((rows, cols, 4), np.int64)
    corner_edges(prim, dirs, pos, scene.v0, scene.normal, np.ascontiguousarray(scene.material, np.int32),
                 CREASE_COS, DEPTH_RATIO, edge, key, first)
    edge, key, out = edge.ravel(), key.reshape(-1, 4), first.ravel()
    # an edge block's class: the set of materials at its corners (which id a set gets is
    # immaterial: renderer.pilot.class_pooled_v0 reads only which blocks share one, and its sign)
    out[edge] = -1 - _set_ids(key[edge])
    return out


def _set_ids(key: np.ndarray) -> np.ndarray:
    """(m,) int64 ids of the rows of key (m, 4) (sorted sets of material ids, -1 the sky): equal
    rows the same id, ids in the rows' lexicographic order (np.unique's, axis=0). Packed into one
    int64 a row where the ids fit, since np.unique over rows sorts them as opaque bytes: 0.32 ms
    of corner_classes' 0.54 on the Cornell box at 128^2; rows whose ids do not fit (digits^4 >=
    2^62: from ~46000 materials, which overflowed as packed before session 29) go to np.unique's
    rows."""
    if key.size == 0:
        return np.zeros(0, np.int64)
    digits = int(key.max()) + 2  # the values -1 .. max, shifted to 0 .. digits - 1
    if int(key.min()) < -1 or digits ** key.shape[1] >= 1 << 62:
        return np.unique(key, axis=0, return_inverse=True)[1].reshape(-1).astype(np.int64)
    packed = np.zeros(key.shape[0], np.int64)
    for c in range(key.shape[1]):
        packed = packed * digits + (key[:, c] + 1)
    return np.unique(packed, return_inverse=True)[1].reshape(-1).astype(np.int64)


def outline_classes(classes: np.ndarray, blocks: np.ndarray) -> np.ndarray:
    """corner_classes' (columns * rows,) classes with the `blocks` (int64 grid ids, repeats
    allowed: those of the emitter outlines' pixels, renderer.emitter_edges.outline_pixels) of
    renderer.pilot.PLAIN_CLASS: the plain pilot's V_0, pooled with no class. A light smaller than
    a block, or a strip of one seen edge on, can miss all four of a block's corners, and the block
    is classed as the surface around it; a sample on the light then gave that block a V_0
    ~1e3-1e9 x the surface's, and the class window (17 x 17 blocks) lent it to all its neighbours:
    at 96^2, image_relmse at ~8 spp, the mean N of many_lights (bench/untuned_scenes.py) 12.6 ->
    123 without this, tiny_light's 16 -> 4270 (one seed in 8 at 34000) against 21. The plain V_0
    (its 3 x 3 neighbours, and the outline's floors, renderer.emitter_edges.floors_on), not a
    class of each block's own (its own 2 samples and the floors): achieved / requested at 96^2,
    12 seeds, own class -> plain, corridor 1.37 -> 1.27, big_emitter 1.40 -> 1.31, many_lights
    1.23 -> 1.16 (without class pooling 1.21, 1.28, 1.11)."""
    out = np.array(classes, np.int64)
    out[np.asarray(blocks, np.int64)] = PLAIN_CLASS
    return out


def sun_classes(scene, classes: np.ndarray, width: int, height: int) -> np.ndarray:
    """corner_classes' (columns * rows,) classes with each block the sky's sun disc may fall in,
    and its neighbours (the direction of the block's centre within the sun's angular radius plus
    3.5 half diagonals of the block), of renderer.pilot.PLAIN_CLASS: the sun is no geometry, its
    blocks' corners see the sky, and one pilot sample on the disc lent its V_0 to 17 x 17 blocks
    of the sky class (a sky and a ground plane at 96^2, the sun of 0.5 deg radius in view,
    image_relmse 2e-2: mean N 1.4 without the classes, 1900-4100 with, 4 seeds). Not a class of
    its own (each block's own 2 samples): they mostly miss the disc, and the plan under-sized it;
    achieved / requested (8 seeds) 2.07 so, 1.66 with the plain V_0 on the disc's blocks alone
    (1.5 half diagonals), 1.41 with their neighbours, as without the classes (1.43)."""
    if not scene.has_sun:
        return classes
    cam = scene.camera
    cols, rows = grid(width, height)
    b = block_size(width, height)
    if _sun_far_from_view(scene, width, height, b):
        return classes

    y, x = np.divmod(np.arange(cols * rows), cols)
    x0, y0 = x * b, y * b
    x1, y1 = np.minimum(x0 + b, width), np.minimum(y0 + b, height)
    centre = image_directions(cam, (x0 + x1) / 2.0, (y0 + y1) / 2.0)
    half = np.arccos(np.clip(np.sum(centre * image_directions(cam, x0, y0), axis=1), -1, 1))
    sun = np.arccos(np.clip(centre @ np.asarray(scene.sun_dir, np.float64), -1.0, 1.0))
    blocks = np.flatnonzero(sun <= np.arccos(np.clip(scene.sun_cos_half, -1.0, 1.0)) + 3.5 * half)
    out = np.array(classes, np.int64)
    out[blocks] = PLAIN_CLASS
    return out


def _sun_far_from_view(scene, width: int, height: int, b: int) -> bool:
    """Whether no block's centre can come within sun_classes' reach of the sun (its angular
    radius plus 3.5 block half diagonals): the sun's angle from the view axis exceeds the view's
    half diagonal plus twice that reach, the half diagonal of a block bounded by its diagonal on
    the image plane at unit distance (an angle is at most the chord it subtends there). A sun
    behind the camera or far off to a side (the mountains') skips the per-block pass (~0.6 ms
    at 128^2)."""
    cam = scene.camera
    th, tv = float(cam.tan_half_h), float(cam.tan_half_v)
    fwd = np.asarray(cam.forward, np.float64)
    sun = np.asarray(scene.sun_dir, np.float64)
    off_axis = float(np.arccos(np.clip(fwd @ sun / max(np.linalg.norm(fwd) * np.linalg.norm(sun), 1e-300), -1.0, 1.0)))
    view = float(np.arctan(np.hypot(th, tv)))
    block = b * np.hypot(2.0 * th / width, 2.0 * tv / height)  # a block's diagonal on the image plane
    reach = float(np.arccos(np.clip(scene.sun_cos_half, -1.0, 1.0))) + 3.5 * 0.5 * block
    return off_axis > view + 2.0 * reach
