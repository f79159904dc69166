"""The emitter outlines' own camera rays and the floors they put on the plan (renderer.emitter_edges)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from renderer.budget import Tolerance
from renderer.emitter_edges import edge_moments, floors_on, outline_pixels
from renderer.geometry import compile_scene
from renderer.job import JobSettings, schedule
from renderer.local import render_to_tolerance
from renderer.scene import load_scene
from renderer.tracer import TraceSettings

DATA = Path(__file__).parent.parent / "data"


def _quad_light_scene(facing: bool = True, z: float = 0.0, size: int = 32):
    """A 0.5 x 0.5 light square in front of a camera at z = 3 looking down -z, nothing else."""
    nz = 1.0 if facing else -1.0
    doc = {"camera": {"position": [0, 0, 3], "look_at": [0, 0, 0], "up": [0, 1, 0], "vfov_deg": 40,
                      "width": size, "height": size},
           "materials": {"light": {"albedo": [0, 0, 0], "emission": [10, 10, 10]}},
           "shapes": [{"type": "quad", "corner": [-0.25, -0.25, z], "edge_u": [0.5, 0, 0] if nz > 0 else [0, 0.5, 0],
                       "edge_v": [0, 0.5, 0] if nz > 0 else [0.5, 0, 0], "material": "light"}],
           "max_depth": 4}
    return compile_scene(load_scene(doc))


def test_the_outline_of_a_light_square_is_its_edge_pixels_and_their_neighbours():
    scene = _quad_light_scene()
    px = outline_pixels(scene)
    mask = np.zeros(32 * 32, bool)
    mask[px] = True
    mask = mask.reshape(32, 32)
    # the square spans 0.25 / (3 tan 20 deg) of the half-image each way: pixels 12.3 .. 19.7; its
    # two triangles' shared diagonal (x + y = 32) is walked too (a cheap false positive: the rays
    # then see no spread there)
    assert mask[14, 12] and mask[14, 19] and mask[12, 14] and mask[19, 14] and mask[16, 16]
    assert not mask[14, 14] and not mask[0, 0] and not mask[16, 2]  # inside, and far outside
    e = edge_moments(scene, seed=3)
    assert np.array_equal(e.pixels, px) and np.all(np.isfinite(e.mean)) and np.all(e.var >= 0)
    # a pixel the edge halves sees 10 on half its area: variance ~25; one outside sees nothing
    row = 16 * 32 + np.arange(32)
    edge = [p for p in row if p in set(px.tolist()) and 3.0 < e.mean[np.searchsorted(px, p)] < 7.0]
    assert edge and all(10.0 < e.var[np.searchsorted(px, p)] < 26.0 for p in edge)
    again = edge_moments(scene, seed=3, threads=1)  # the same bytes on any thread count
    assert np.array_equal(again.mean, e.mean) and np.array_equal(again.var, e.var)


@pytest.mark.parametrize("facing, z", [(False, 0.0), (True, 5.0)])
def test_a_light_facing_away_or_behind_the_camera_has_no_outline(facing, z):
    assert outline_pixels(_quad_light_scene(facing=facing, z=z)).size == 0
    assert edge_moments(_quad_light_scene(facing=facing, z=z), seed=0) is None


def test_a_light_through_the_camera_plane_is_clipped_and_marks_what_is_in_front():
    """A long light strip from behind the camera to far in front: its projection is unbounded
    near the camera plane; clipped, it marks finitely many pixels, all on the image."""
    doc = {"camera": {"position": [0, 0, 0], "look_at": [0, 0, -1], "up": [0, 1, 0], "vfov_deg": 60,
                      "width": 24, "height": 24},
           "materials": {"light": {"albedo": [0, 0, 0], "emission": [1, 1, 1]}},
           "shapes": [{"type": "quad", "corner": [-0.5, -1, 5], "edge_u": [1, 0, 0], "edge_v": [0, 0, -50],
                       "material": "light"}]}
    px = outline_pixels(compile_scene(load_scene(doc)))
    assert 0 < px.size < 24 * 24 and px.max() < 24 * 24


def test_floors_on_blocks_take_the_largest_of_their_pixels():
    from renderer.emitter_edges import EdgeMoments
    # the I floor is the mean less LOW_Z = 3 standard errors, sqrt(var / samples), at least 0
    e = EdgeMoments(pixels=np.array([0, 1, 5]), mean=np.array([1.0, 3.0, 2.0]), var=np.array([4.0, 1.0, 9.0]),
                    samples=9)
    v, m, nu = floors_on(e, 6)
    assert v.tolist() == [4, 1, 0, 0, 0, 9] and m.tolist() == [0, 2, 0, 0, 0, 0] and nu.tolist() == [8, 8, 0, 0, 0, 8]
    v, m, _ = floors_on(e, 2, cell=np.array([0, 0, 0, 1, 1, 1]))
    assert v.tolist() == [4, 9] and m.tolist() == [2, 0]
    assert floors_on(None, 4) is None
    # rays per pixel of their own: each pixel's standard error, and a cell's dof from its fewest
    e = EdgeMoments(pixels=np.array([0, 1, 5]), mean=np.array([1.0, 3.0, 2.0]), var=np.array([4.0, 1.0, 9.0]),
                    samples=np.array([9, 1, 64]))
    v, m, nu = floors_on(e, 2, cell=np.array([0, 0, 0, 1, 1, 1]))
    assert m.tolist() == [0, 0.875] and nu.tolist() == [0, 63]


def test_outline_rays_go_to_the_crossed_pixels_first_when_they_do_not_all_fit():
    from renderer.emitter_edges import IMAGE_RAYS_PER_PIXEL as per_px, MIN_SAMPLES, outline_samples
    crossed = np.array([True, False, True, False, False])
    # all fit: every outline pixel its 512
    assert outline_samples(crossed, n=5 * 512 // per_px, samples=512).tolist() == [512] * 5
    # 100 rays: the 3 others MIN_SAMPLES each, the crossed ones the rest in equal shares
    n = 100 // per_px + 1
    budget = per_px * n
    got = outline_samples(crossed, n=n, samples=512)
    first = (budget - 3 * MIN_SAMPLES) // 2
    assert got.tolist() == [first, MIN_SAMPLES, first, MIN_SAMPLES, MIN_SAMPLES]
    # a crossed pixel is never below MIN_SAMPLES, however many there are
    many = outline_samples(np.ones(1000, bool), n=10, samples=512)
    assert (many == MIN_SAMPLES).all()
    # room left over after the crossed ones' 512 goes to the others
    got = outline_samples(crossed, n=(2 * 512 + 3 * 100) // per_px, samples=512)
    assert got[crossed].tolist() == [512, 512] and (got[~crossed] >= 100 - per_px).all() and (got[~crossed] < 512).all()
    assert outline_samples(np.zeros(0, bool), n=10).size == 0


class _Stop(Exception):
    pass


def test_a_light_on_a_hundredth_of_a_pixel_gets_the_samples_it_needs_in_every_seed():
    """The QA room's light covers ~1% of one pixel: its camera-level variance, ~3e5 (a
    32768-sample reference), needs ~4.5M samples at pixel_absolute 0.255, n_max (2^20) and a
    predicted error over the tolerance. Its 2-4 sample pilot misses it in most seeds, and the plan
    gave that pixel 7-256 samples in 4 of 6 (achieved error 268x the tolerance); with the outline's
    own rays it is at n_max in every seed."""
    scene = compile_scene(load_scene(json.loads((DATA / "tiny_light_room.json").read_text())))
    trace = TraceSettings(max_depth=8)
    job = JobSettings(tolerance=Tolerance(mode="pixel_absolute", value=0.255))
    e = edge_moments(scene, seed=0)
    light = int(e.pixels[np.argmax(e.var)])
    n_max, with_edges, without = job.budget.n_max, [], []

    for seed in range(6):
        got = {}

        def stop(sched, tasks):
            got["sched"] = sched
            raise _Stop

        with pytest.raises(_Stop):
            render_to_tolerance(scene, job, seed=seed, trace=trace, on_schedule=stop)
        with_edges.append(int(got["sched"].plan.N[light]))
        assert got["sched"].plan.predicted_error > 0.255
        W = H = 48
        from renderer.pilot_rounds import pilot_tasks
        from renderer.tasks import merge_rendered
        sums, tree = merge_rendered(scene, pilot_tasks(W, H, job), seed, W * H, trace,
                                    levels=len(job.pilot_rates))
        without.append(int(schedule(sums, tree, W, H, job).plan.N[light]))
    assert with_edges == [n_max] * 6, with_edges
    assert min(without) < n_max // 100, without  # the pilot alone: the point of the outline pass


def test_an_outline_across_the_whole_view_gets_fewer_rays_each():
    """A wall of small lights: every pixel is on an outline. 512 rays each would be ~40 pilot
    samples' worth; the pass keeps to IMAGE_RAYS_PER_PIXEL rays per image pixel in all."""
    from renderer.emitter_edges import IMAGE_RAYS_PER_PIXEL, MIN_SAMPLES
    shapes = [{"type": "quad", "corner": [-2 + 0.25 * i, -2 + 0.25 * j, 0], "edge_u": [0.2, 0, 0],
               "edge_v": [0, 0.2, 0], "material": "light"} for i in range(16) for j in range(16)]
    doc = {"camera": {"position": [0, 0, 3], "look_at": [0, 0, 0], "up": [0, 1, 0], "vfov_deg": 60,
                      "width": 32, "height": 32},
           "materials": {"light": {"albedo": [0, 0, 0], "emission": [1, 1, 1]}}, "shapes": shapes}
    scene = compile_scene(load_scene(doc))
    e = edge_moments(scene, seed=1)
    assert e.pixels.size > 0.9 * 32 * 32
    assert MIN_SAMPLES <= e.samples.min() and e.samples.sum() <= IMAGE_RAYS_PER_PIXEL * 32 * 32 + MIN_SAMPLES * e.pixels.size
    assert e.samples[e.crossed].min() >= e.samples[~e.crossed].max(initial=0)  # the crossed ones first
    assert np.all(np.isfinite(e.var)) and e.var.max() > 0


def _coverage(scene, corners: np.ndarray, sub: int = 24) -> np.ndarray:
    """(W * H,) share of each pixel's area (a sub x sub grid of points) that sees the convex
    polygon `corners` (k, 2) on the plane z = 0, for the light scenes above (camera at z = 3
    looking down -z, up +y)."""
    cam = scene.camera
    W, H = int(cam.width), int(cam.height)
    s = (np.arange(sub) + 0.5) / sub
    px = (np.arange(W)[:, None] + s[None, :]).ravel()
    py = (np.arange(H)[:, None] + s[None, :]).ravel()
    X = 3.0 * (2.0 * px / W - 1.0) * float(cam.tan_half_h)
    Y = 3.0 * (1.0 - 2.0 * py / H) * float(cam.tan_half_v)
    Xg, Yg = np.meshgrid(X, Y)  # (H sub, W sub)
    inside = np.ones(Xg.shape, bool)
    for a, b in zip(corners, np.roll(corners, -1, axis=0)):  # counter-clockwise: left of every edge
        inside &= (b[0] - a[0]) * (Yg - a[1]) - (b[1] - a[1]) * (Xg - a[0]) >= 0
    return inside.reshape(H, sub, W, sub).mean(axis=(1, 3)).ravel()


@pytest.mark.parametrize("turn", [0.0, 0.4])
def test_crossed_pixels_hold_every_partial_cover_and_near_ones_none(turn):
    """mark_outlines' CROSSED pixels include every pixel the light covers in part, however
    little (a square turned by `turn` radians, so its edges cut pixel corners at every angle);
    a NEAR pixel is covered wholly or not at all, which is what lets renderer.pilot pool it
    without the seen pixels (renderer.emitter_edges.outline_cells)."""
    from renderer.emitter_edges import outline_mask
    from renderer.emitter_edges_kernel import CROSSED, NEAR
    c, s = np.cos(turn), np.sin(turn)
    corners = np.array([[-0.25, -0.25], [0.25, -0.25], [0.25, 0.25], [-0.25, 0.25]]) @ np.array([[c, s], [-s, c]])
    a, u, v = corners[0], corners[1] - corners[0], corners[3] - corners[0]
    doc = {"camera": {"position": [0, 0, 3], "look_at": [0, 0, 0], "up": [0, 1, 0], "vfov_deg": 40,
                      "width": 32, "height": 32},
           "materials": {"light": {"albedo": [0, 0, 0], "emission": [10, 10, 10]}},
           "shapes": [{"type": "quad", "corner": [a[0], a[1], 0], "edge_u": [u[0], u[1], 0],
                       "edge_v": [v[0], v[1], 0], "material": "light"}]}
    scene = compile_scene(load_scene(doc))
    mask, cover = outline_mask(scene), _coverage(scene, corners)
    partial = (cover > 0) & (cover < 1)
    assert partial.sum() > 20 and np.all(mask[partial] == CROSSED)
    near = mask == NEAR
    assert near.sum() > 20 and np.all((cover[near] == 0) | (cover[near] == 1))
    assert np.array_equal(np.flatnonzero(mask), outline_pixels(scene))


def test_outline_cells_are_quiet_only_where_no_outline_crosses_and_the_rays_saw_nothing():
    from renderer.emitter_edges import EdgeMoments, outline_cells
    e = EdgeMoments(pixels=np.array([0, 1, 2, 3, 5]), mean=np.array([0.0, 2.0, 0.0, 0.0, 0.0]),
                    var=np.array([0.0, 1.0, 0.0, 0.0, 0.0]), samples=9,
                    crossed=np.array([False, True, True, False, False]))
    quiet, seen = outline_cells(e, 6)
    # 2: crossed, its rays may have missed a sliver of the light; 4: no outline near it
    assert quiet.tolist() == [True, False, False, True, False, True]
    assert seen.tolist() == [False, True, False, False, False, False]
    # a block is quiet when every outline pixel in it is, seen when any is
    quiet, seen = outline_cells(e, 3, cell=np.array([0, 0, 1, 1, 2, 2]))
    assert quiet.tolist() == [False, False, True] and seen.tolist() == [True, False, False]
    assert outline_cells(None, 4) is None
