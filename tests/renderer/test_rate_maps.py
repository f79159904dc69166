"""The rate maps reproduce the paper's observations (issue 3, item 6; pictures in docs/rate_maps.md).

Bolin & Meyer, figures 2 and 3: on the low-frequency mountain few camera rays but many
first-bounce rays in the interior, more camera rays at the edges; in the radiosity box more
camera rays around edges and the light and splitting at the first bounce on floor and walls.
Pilot and scheduling only (rates do not depend on the tolerance), small images.
"""
from __future__ import annotations


import numpy as np

from conftest import example_scene
from renderer.budget import Tolerance
from renderer.job import JobSettings, schedule
from renderer.pilot_rounds import pilot_tasks
from renderer.tasks import merge_results, run_tasks



def plan_of(name: str, size: int, pilot_spp: int = 8):
    scene = example_scene(name, size)
    job = JobSettings(tolerance=Tolerance(mode="pixel_relative", value=0.05), pilot_spp=pilot_spp)
    tasks = pilot_tasks(size, size, job)
    sums, stats = merge_results(size * size, tasks, run_tasks(scene, tasks, 4),
                                levels=len(job.pilot_rates))
    sched = schedule(sums, stats, size, size, job)
    hits = stats.n_int[:, 1].reshape(size, size)  # camera samples that hit a surface
    return sched.plan, hits, pilot_spp, sums.image().reshape(size, size, 3)


def full_neighbourhood(mask: np.ndarray) -> np.ndarray:
    """Pixels whose 3 x 3 neighbourhood is all in `mask` (the image border excluded)."""
    out = np.zeros_like(mask)
    m = mask
    out[1:-1, 1:-1] = np.logical_and.reduce([m[1 + dy:m.shape[0] - 1 + dy, 1 + dx:m.shape[1] - 1 + dx]
                                             for dy in (-1, 0, 1) for dx in (-1, 0, 1)])
    return out


def test_mountain_few_camera_rays_many_first_bounce_rays_inside_more_at_edges():
    size = 48
    plan, hits, P, _ = plan_of("mountain_low", size)
    N = plan.N.reshape(size, size)
    r1 = plan.rates[:, 0].reshape(size, size)
    interior = full_neighbourhood(hits == P)
    silhouette = (hits > 0) & (hits < P)  # pixels the terrain only partly covers
    assert interior.sum() > 100 and silhouette.sum() > 10
    print(f"mountain: median r1 inside {np.median(r1[interior]):.2f}; median N inside "
          f"{np.median(N[interior]):.0f}, at the silhouette {np.median(N[silhouette]):.0f}")
    assert np.median(r1[interior]) >= 1.5
    assert np.median(N[silhouette]) > 2 * np.median(N[interior])


def test_radiosity_box_more_camera_rays_at_edges_and_light_splitting_at_first_bounce():
    size = 48
    plan, hits, P, img = plan_of("radiosity_box", size)
    N = plan.N.reshape(size, size)
    r1 = plan.rates[:, 0].reshape(size, size)
    light = img.mean(axis=2) > 5.0
    surfaces = full_neighbourhood(~light) & (hits == P)
    # light edges: non-light pixels next to the light and light pixels next to a non-light one
    near_light = ~full_neighbourhood(~light) & ~full_neighbourhood(light)
    print(f"radiosity box: median r1 on surfaces {np.median(r1[surfaces]):.2f}; median N "
          f"surfaces {np.median(N[surfaces]):.0f}, around the light {np.median(N[near_light]):.0f}")
    assert light.sum() >= 1 and near_light.sum() >= 4
    assert np.median(r1[surfaces]) > 1.5
    assert np.median(N[near_light]) > 2 * np.median(N[surfaces])
