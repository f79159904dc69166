"""bench/report's pure parts: reading time-to-error off a curve, the Mitsuba sky conversion keeping
the sky's power, the PLY export, the hard scene being valid. (No matplotlib, no Mitsuba needed.)"""
import math

import numpy as np
import pytest

from bench.report import mitsuba_adapter, scenes
from bench.report import summary
from bench.report.curves import EXTEND_TO, _next, relmse_from_spread, time_to
from renderer.geometry import compile_scene
from renderer.scene import load_scene


def _pts(pairs):
    return [{"t": t, "e": e} for t, e in pairs]


def test_time_to_interpolates_in_log_log():
    # relMSE = 1e-2 / t: 1e-3 is reached at t = 10 exactly
    t, how = time_to(_pts([(1.0, 1e-2), (4.0, 2.5e-3), (20.0, 5e-4)]))
    assert how == "interpolated" and t == pytest.approx(10.0, rel=1e-12)


def test_time_to_extrapolates_only_a_little_and_never_along_a_rising_curve():
    t, how = time_to(_pts([(1.0, 4e-3), (2.0, 2e-3)]))
    assert how == "extrapolated" and t == pytest.approx(4.0, rel=1e-12)
    assert time_to(_pts([(1.0, 4e-2), (2.0, 2e-2)]))[0] is None  # 1e-3 is 20x away: not read off
    assert time_to(_pts([(1.0, 2e-3), (2.0, 3e-3)]))[0] is None  # error grows with time


def test_sky_envmap_keeps_the_sky_power_and_the_sun_disk_the_sun_power():
    sc = scenes.load("mountain_low", size=(16, 16))
    cs = sc.compiled
    env = mitsuba_adapter.sky_envmap(cs).astype(np.float64)
    H, W = env.shape[:2]
    theta = np.arange(H) * np.pi / (H - 1)  # Mitsuba: row i at v = i / (H - 1), bilinear
    w = np.sin(theta) * (np.pi / (H - 1)) * (2 * np.pi / W)
    got = (env * w[:, None, None]).sum(axis=(0, 1))
    sky = 2 * np.pi * (cs.sky_horizon + 0.5 * (cs.sky_zenith - cs.sky_horizon)) + 2 * np.pi * cs.sky_ground
    np.testing.assert_allclose(got, sky, rtol=2e-3)  # the gradient alone: the sun is the disk
    disk = mitsuba_adapter.sun_disk(cs, sc.doc["camera"]["position"])
    p, n = np.array(disk["position"]), np.array(disk["normal"])
    np.testing.assert_allclose(n, -cs.sun_dir, atol=1e-12)
    # seen from the scene the disk subtends the sun's solid angle and carries the sun plus the sky it hides
    dist = np.linalg.norm(p - (cs.v0.min(axis=0) + cs.v0.max(axis=0)) / 2)
    solid = 2 * np.pi * (1 - dist / np.hypot(dist, disk["radius"]))
    assert solid == pytest.approx(2 * np.pi * (1 - cs.sun_cos_half), rel=1e-3)
    y = cs.sun_dir[1]
    np.testing.assert_allclose(disk["radiance"], cs.sun_radiance + cs.sky_horizon + (cs.sky_zenith - cs.sky_horizon) * y)
    # far enough that its parallax is a small part of the sun's radius
    assert disk["radius"] / dist > 100 * np.linalg.norm(cs.v0.max(axis=0) - cs.v0.min(axis=0)) / dist


def test_ply_export_holds_every_triangle(tmp_path):
    tris = np.random.default_rng(1).normal(size=(5, 3, 3))
    path = tmp_path / "m.ply"
    mitsuba_adapter._write_ply(path, tris)
    raw = path.read_bytes()
    head, body = raw.split(b"end_header\n", 1)
    assert b"element vertex 15" in head and b"element face 5" in head
    verts = np.frombuffer(body[:15 * 12], "<f4").reshape(5, 3, 3)
    np.testing.assert_allclose(verts, tris, rtol=1e-6)
    faces = np.frombuffer(body[15 * 12:], dtype=[("k", "u1"), ("i", "<i4", 3)])
    assert (faces["k"] == 3).all() and faces["i"].ravel().tolist() == list(range(15))


def test_gap_room_is_valid_and_closed_above():
    doc = scenes.gap_room_doc()
    cs = compile_scene(load_scene(doc))
    assert cs.emit_tri.size == 2 and not cs.warnings
    assert math.isclose(cs.emit_area, 0.25)


def test_a_sweep_short_of_1e3_is_extended_the_right_way():
    # camera samples: the error falls as 1/spp, so the next count is larger
    spp = _next([{"x": 100, "e": 2e-3}, {"x": 200, "e": 1.2e-3}])
    assert spp == pytest.approx(200 * 1.2e-3 / EXTEND_TO)
    # a requested tolerance: the error falls with it, so the next one is tighter, from the best point
    tol = _next([{"x": 7e-4, "e": 1.05e-3}, {"x": 9.2e-4, "e": 1.18e-3}], error_falls_with_x=False)
    assert tol == pytest.approx(7e-4 * EXTEND_TO / 1.05e-3) and tol < 7e-4
    assert _next([{"x": 100, "e": 9e-4}]) is None  # 1e-3 reached: nothing to add


def test_relmse_from_the_runs_spread_ignores_the_reference_noise():
    """Three runs with a known noise level: the spread-based relMSE finds it whatever the noise of
    the reference (which only the reference-based figure sees), and the calibration rows carry it."""
    rng = np.random.default_rng(5)
    truth = np.full((32, 32, 3), 0.5)
    noisy_ref = scenes.Reference(image=truth + rng.normal(0, 0.2, truth.shape), var=np.full(truth.shape, 0.04),
                                 renderer="test", seconds=0.0)
    runs = [truth + rng.normal(0, 0.05, truth.shape) for _ in range(3)]
    expect = float(np.mean(0.05 ** 2 / (noisy_ref.image ** 2 + scenes.RELMSE_EPS)))
    assert relmse_from_spread(runs, noisy_ref) == pytest.approx(expect, rel=0.08)
    assert relmse_from_spread(runs[:1], noisy_ref) is None
    data = {"mitsuba": {"available": False, "reason": "test"}, "scenes": [{"name": "s", "size": [32, 32], "curves": {"tolfarm": [{"x": 1e-3, "t": 1.0, "e": 2e-3, "relmse_spread": 1.1e-3}]},
                        "pixel_modes": [{"mode": "pixel_relative", "requested": 0.1, "q_sized": 0.81,
                                         "q_sized_spread": -0.01, "sized_share": 0.6}]}]}
    rows = summary.calibration_ratios(data)
    assert rows[0] == ("s", "image_relmse", 1e-3, pytest.approx(2.0), pytest.approx(1.1), None)
    # a pixel mode's ratio is in the tolerance's units: the RMS error over the target, sqrt(q);
    # a negative q (the reference's noise subtracted) reads as 0, not as a NaN
    assert rows[1] == ("s", "pixel_relative", 0.1, pytest.approx(0.9), 0.0, 0.6)
    goal = summary.goals(data)[-1]
    assert "from the spread" in goal and "not met" in goal  # judged from the spread: 1.1 yes, 0.0 no


def test_uniform_tolfarm_and_peer_points_are_measured_interleaved(monkeypatch):
    """Repeat k of every uniform and tolfarm point, then the peer's repeat k, runs before repeat
    k + 1 of any (real renders of an 8 x 8 Cornell box; the run functions are only wrapped to log
    their order; the peer's sweep is a fixed answer, Mitsuba being a bench-only dependency)."""
    from bench.report import curves
    sc = scenes.load("cornell", size=(8, 8))
    ref = scenes.Reference(image=np.full((8, 8, 3), 0.2), var=np.zeros((8, 8, 3)), renderer="test", seconds=0.0)
    order = []
    real_u, real_t = curves._uniform_run, curves._tolfarm_run
    monkeypatch.setattr(curves, "_uniform_run", lambda s, r, spp, rep: order.append(("u", spp, rep)) or real_u(s, r, spp, rep))
    monkeypatch.setattr(curves, "_tolfarm_run", lambda s, r, tol, rep: order.append(("t", tol, rep)) or real_t(s, r, tol, rep))
    monkeypatch.setattr(curves, "MAX_EXTRA", 0)
    sweep = {"points": [{"spp": 4, "times": [0.1], "relmse": [0.01], "rmse": [0.1]}], "threads": 2, "load_s": 0,
             "cold_s": 0, "rfilter": "BoxFilter", "mitsuba": "3", "drjit": "1", "libllvm": "x"}
    upts, tpts, keep, peer = curves.paired_curves(sc, ref, [1, 2], [0.5], repeats=2,
                                                  peer=lambda rep: order.append(("m", rep)) or sweep)
    assert order == [("u", 1, 0), ("u", 2, 0), ("t", 0.5, 0), ("m", 0), ("u", 1, 1), ("u", 2, 1), ("t", 0.5, 1),
                     ("m", 1)]
    assert peer == [sweep, sweep]
    m = curves.mitsuba_curve(None, sc, ref, "llvm_ad_rgb", [1e-3], 2, 4, sweeps=peer, k=0.04)
    assert m["interleaved"] and [p["x"] for p in m["points"]][0] == 4 and m["points"][0]["times"] == [0.1, 0.1]
    assert [p["x"] for p in upts] == [1, 2] and [p["x"] for p in tpts] == [0.5]
    assert all(len(p["times"]) == 2 and np.isfinite(p["e"]) for p in upts + tpts)
    assert keep["tolerance"] == 0.5 and keep["result"].out.image.shape == (8, 8, 3)


def test_goal_two_names_the_planner_figure_for_what_it_is_and_reports_the_largest_as_the_bound():
    c = {"planner_gain": 1.418, "continuous_gain": 1.44, "allocation_only_gain": 1.433,
         "optimal_rates_gain": 1.623, "bound_gain": 1.623, "truth_spp": 256}
    below = summary.model_note(c, 3.0)
    assert "default planner fed exact pilot statistics gives 1.42x" in below and "256-sample" in below
    assert "1.44x at the plan's rates" in below and "1.43x at rates 1" in below
    assert "1.62x at the rates minimising Var[F] x C" in below  # the figure that bounds every choice of rates
    assert "bound is the largest, 1.62x" in below and "no choice of rates and N reaches it" in below
    assert "ceiling" not in below
    # the largest figure decides: the plan's rates at 1.44 and rates 1 at 1.43 miss 1.5, the optimal rates not
    assert "below the goal" not in summary.model_note(c, 1.5)
    # without the optimal-rates figure (older results) the verdict says what was not measured
    no_opt = {k: v for k, v in c.items() if k != "optimal_rates_gain"}
    assert "other rates not measured" in summary.model_note(no_opt, 1.5)
    # results of older runs: the planner's figure was stored as "ceiling_gain", without the continuous one
    old = summary.model_note({"ceiling_gain": 1.37, "allocation_only_gain": 1.30, "truth_spp": 256}, 1.5)
    assert "gives 1.37x uniform" in old and "bound is the largest, 1.37x" in old and "below the goal of 1.5x" in old
    assert summary.model_note(None, 1.5) == ""


def test_goal_two_states_the_held_out_figures_the_largest_swap_and_the_rendered_oracle():
    c = {"planner_gain": 1.874, "continuous_gain": 1.936, "allocation_only_gain": 1.433,
         "optimal_rates_gain": 2.274, "bound_gain": 2.274, "truth_spp": 256,
         "held_out_planner_gain": 1.773, "held_out_optimal_gain": 2.056,
         "swaps": {"pilot_spp": 4, "seeds": 3, "pilot": 1.236, "pilot_rates": 1.698, "V0": 1.657, "V0_rates": 1.844,
                   "Vs": 1.229, "Vs_rates": 1.7, "Hs": 1.234, "p": 1.236, "t": 1.234, "I": 1.24, "B": 1.277}}
    note = summary.model_note(c, 3.0)
    assert "independent 256-sample pilot" in note and "planner's plan 1.77x" in note and "optimal rates 2.06x" in note
    assert "4-sample pilot's plan, in one round (median of 3), scores 1.24x there (1.70x at its rates" in note
    assert "V_0 (the camera level's variance) swapped in alone 1.66x (1.84x at its rates with the best N)" in note
    assert "any other single statistic at most 1.28x" in note and "its V_0 costs the plan most" in note
    assert "independent" not in summary.model_note({k: v for k, v in c.items() if not k.startswith(("held", "swaps"))}, 3.0)
    assert "real jobs" not in note  # results from before the realized figures
    real = summary.model_note({**c, "realized_seeds": 3, "realized": 1.271, "realized_rates": 1.398,
                               "realized_pilot_share": 0.0557}, 3.0)
    assert ("real jobs at 1e-3 (the default settings: their pilot, plan and both rounds; median of 3), scored "
            "there: 1.27x in rays, 1.40x at their rates with the best N") in real and "the pilot 5.6% of their rays" in real
    # the rendered plan against uniform's curve at its own relMSE: 1e-3 in 0.02 s against 2e-3 in 0.01 s and
    # 5e-4 in 0.04 s (relMSE x time constant), so 0.02 s at 1e-3; the oracle took 0.01 s: 2x
    uni = [{"x": 1, "t": 0.01, "e": 2e-3}, {"x": 4, "t": 0.04, "e": 5e-4}]
    sc = {"curves": {"uniform": uni}, "oracle": {"times": [0.01, 0.011, 0.009], "t": 0.01, "e": 1e-3}}
    o = summary.oracle_note(sc, 3.0)
    assert "relMSE 0.001 in 0.01 s" in o and "takes 0.02 s: 2.00x" in o and "below the goal of 3x" in o
    assert "at or above the goal of 1.5x" in summary.oracle_note(sc, 1.5)
    assert summary.oracle_note({"curves": {"uniform": uni}}, 3.0) == ""


def test_the_deeper_target_is_read_off_where_the_sweeps_reach_it():
    """summary.deep: times and ratios at the scene's deep_target from the same curves (log-log
    interpolation), nothing for a scene swept only to 1e-3."""
    def curve(pairs):
        return [{"x": i, "t": t, "e": e, "times": [t, t], "relmse": [e, e]} for i, (t, e) in enumerate(pairs)]
    sc = {"name": "m", "size": [8, 8], "deep_target": 1e-4,
          "curves": {"tolfarm": curve([(1.0, 1e-3), (4.0, 8e-5)]), "uniform": curve([(0.5, 1e-3), (5.0, 8e-5)]),
                     "mitsuba_llvm": curve([(0.5, 2e-3), (10.0, 5e-5)])}}
    d = summary.deep(sc)
    t_tol = 10 ** (np.log10(1.0) + (np.log10(4.0) - np.log10(1.0)) * (np.log10(1e-4) - np.log10(1e-3))
                   / (np.log10(8e-5) - np.log10(1e-3)))
    assert d["t"]["tolfarm"] == pytest.approx(t_tol, rel=1e-9)
    assert d["tol_over_uniform"] == pytest.approx(d["t"]["tolfarm"] / d["t"]["uniform"])
    assert d["tol_over_llvm"] < 1  # tolfarm's curve is the steeper one
    assert summary.deep({**sc, "deep_target": None}) is None


def test_a_cached_reference_serves_if_quiet_enough_or_stopped_by_its_caps():
    img = np.full((4, 4, 3), 0.5)
    quiet = scenes.Reference(img, np.full(img.shape, 1e-6), "r", seconds=10.0, spp=1024)
    noisy = scenes.Reference(img, np.full(img.shape, 1e-4), "r", seconds=10.0, spp=1024)
    goal = quiet.noise_relmse * 1.1
    assert scenes._usable(quiet, goal, spp_cap=65536, max_seconds=300)
    assert not scenes._usable(noisy, goal, spp_cap=65536, max_seconds=300)  # asked quieter: re-rendered
    assert scenes._usable(noisy, goal, spp_cap=1024, max_seconds=300)  # it had all its batches
    assert scenes._usable(noisy, goal, spp_cap=65536, max_seconds=10)  # it had all its time
    assert not scenes._usable(None, goal, spp_cap=65536, max_seconds=300)


def test_scaling_section_states_the_farm_speed_up_and_overhead():
    from bench.report.markdown import _scaling

    farm = {"scene": "cornell", "size": [128, 128], "tolerance": 2.5e-4, "repeats": 3,
            "workers": {"1": {"median_s": 6.0}, "2": {"median_s": 3.2}}, "local": {"median_s": 3.0}}
    text = "\n".join(_scaling({"scaling": {"farm": farm, "resolution": [], "resolution_scene": "cornell",
                                           "resolution_tol": 0.01, "resolution_spp": 14,
                                           "triangles": [], "triangles_scene": "mountain_low", "triangles_spp": 8}}, {}))
    assert "Speed-up 1 -> 2 workers 1.88x" in text
    assert "6% (0.20 s; target <= 10%)" in text


def test_resolution_rows_say_where_a_slower_tolfarm_spends_its_time():
    from bench.report.markdown import _scaling

    def row(size, uni, tol):
        return {"size": size, "uniform_spp": 27, "uniform_s": uni, "uniform_relmse": 0.0101, "uniform_times": [uni] * 3,
                "uniform_rays": 1.06e7 * (size / 256) ** 2, "tolfarm_s": tol, "tolfarm_relmse": 0.0108,
                "tolfarm_times": [tol] * 3, "tolfarm_pilot_rays": 2.3e6, "tolfarm_final_rays": 8.4e6,
                "tolfarm_stages_s": {"pilot": 0.12, "scheduling": 0.07, "final": 0.2, "verify": 0.16}}

    sc = {"farm": {}, "resolution_scene": "cornell", "resolution_tol": 0.01, "resolution_spp": 27,
          "triangles": [], "triangles_scene": "mountain_low", "triangles_spp": 8}
    text = "\n".join(_scaling({"scaling": {**sc, "resolution": [row(256, 0.35, 0.55)]}}, {}))
    assert "| 256^2 | 0.12 | 0.07 | 0.2 | 0.16 | 54% | 10.6 / 2.3 / 8.4 |" in text
    assert "slower than uniform here at 256^2" in text and "~27 uniform samples" in text
    faster = "\n".join(_scaling({"scaling": {**sc, "resolution": [row(256, 0.55, 0.35)]}}, {}))
    assert "Where tolfarm's time goes" in faster and "slower than uniform" not in faster



def test_resolution_rows_compare_mitsuba_by_efficiency_and_say_where_it_failed():
    from bench.report.markdown import _scaling

    sc = {"farm": {}, "resolution_scene": "cornell", "resolution_tol": 0.01, "resolution_spp": 27,
          "triangles": [], "triangles_scene": "mountain_low", "triangles_spp": 8}
    base = {"uniform_spp": 27, "uniform_s": 0.3, "uniform_relmse": 0.01, "uniform_times": [0.3] * 3,
            "tolfarm_s": 0.25, "tolfarm_relmse": 0.01, "tolfarm_times": [0.25] * 3}
    llvm = {"llvm_spp": 27, "llvm_s": 0.4, "llvm_relmse": 0.0125, "llvm_times": [0.4] * 3, "llvm_cold_s": 0.5}
    text = "\n".join(_scaling({"scaling": {**sc, "resolution": [{"size": 256, **base, **llvm},
                                                                   {"size": 512, **base,
                                                                    "llvm_error": "Mitsuba run failed: boom"}]}}, {}))
    # efficiency = 1 / (relMSE x s): tolfarm 400, uniform 333, llvm 200
    assert "| 256^2 | 27 | 0.4 | 0.0125 | 2 | 1.67 | 3 | 0.5 |" in text
    assert "512^2 | 27 | 0.4" not in text and "Mitsuba 3 failed at some sizes: Mitsuba run failed: boom" in text
    without = "\n".join(_scaling({"scaling": {**sc, "resolution": [{"size": 256, **base}]}}, {}))
    assert "llvm_ad_rgb at these sizes" not in without

def test_cheap_scenes_take_more_repeats_and_the_header_names_them(monkeypatch):
    """run._deep_config gives the scenes cheap enough for the deeper target cheap_repeats runs a
    point (their ~0.03 s renders are the noisiest), and the header says which ran how many."""
    from bench.report import curves, markdown, run

    cfg = run.config(quick=False)
    monkeypatch.setattr(curves, "spread_probe", lambda sc, spp: 1e-2)  # relMSE x spp: cheap
    sc = scenes.load("mountain_low", 0.25)
    cheap, deep = run._deep_config(sc, cfg)
    assert deep and cheap.repeats == cfg.cheap_repeats > cfg.repeats
    monkeypatch.setattr(curves, "spread_probe", lambda sc, spp: 1e3)  # far too costly to go deeper
    assert run._deep_config(sc, cfg) == (cfg, False)
    data = {"config": {"repeats": 3}, "scenes": [{"name": "cornell", "repeats": 3},
                                                 {"name": "mountain_low", "repeats": 9},
                                                 {"name": "mountain_high", "repeats": 9}]}
    text = markdown._repeats_text(data)
    assert text.startswith("3 run(s) (9 on mountain_low, mountain_high")
    assert markdown._repeats_text({"config": {"repeats": 3}, "scenes": [{"name": "cornell", "repeats": 3}]}) == "3 run(s)"
