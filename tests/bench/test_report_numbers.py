"""bench/report's derived numbers on made-up curves: throughput from the slope of time against
spp, the per-repeat ranges of the headline ratios, the why line's factors, the diagnosis gains
against the headline's, the figures' run counts, the formatting of shares and standard errors.
(No rendering, no matplotlib.)"""
import numpy as np
import pytest

from bench.report import machine, markdown, scenes, summary
from bench.report.curves import linear_fit, repeat_curves

PIX = 100 * 100


def _curve(xs, a, b, k, jitter=(1.0, 1.0, 1.0), runs=3):
    """Points at spp xs: time a + b x spp (times scaled by jitter per run), relMSE k / spp."""
    out = []
    for x in xs:
        times = [(a + b * x) * jitter[r] for r in range(runs)]
        out.append({"x": x, "times": times, "t": sorted(times)[runs // 2], "relmse": [k / x] * runs, "e": k / x,
                    "rmse": [0.1] * runs, "r": 0.1, "rays_per_sample": 3.0})
    return out


def _tolfarm(tols, t_of, pilot_s, sched_s, runs=3):
    out = []
    for tol in tols:
        times = [t_of(tol)] * runs
        out.append({"x": tol, "times": times, "t": times[0], "relmse": [tol] * runs, "e": tol, "rmse": [0.1] * runs,
                    "r": 0.1, "final_t": t_of(tol) - pilot_s - sched_s, "pilot_share": pilot_s / t_of(tol),
                    "runs": [{"pilot_s": pilot_s, "sched_s": sched_s, "pilot_samples": 4 * PIX}] * runs})
    return out


def test_throughput_is_the_slope_not_one_points_samples_per_second():
    # 10 ms fixed cost per render: a point's samples / s would count it as sampling
    pts = _curve([3, 6, 14], a=0.010, b=0.003, k=0.0115)
    a, b = linear_fit(pts)
    assert a == pytest.approx(0.010) and b == pytest.approx(0.003)
    d = summary.diagnosis({"name": "s", "size": [100, 100], "curves": {"uniform": pts}})
    assert d["uniform"]["msamples_s"] == pytest.approx(PIX / 0.003 / 1e6)
    assert d["uniform"]["fixed_s"] == pytest.approx(0.010)
    assert linear_fit(pts[:1]) is None and linear_fit(_curve([1, 2], a=1.0, b=-0.1, k=1)) is None


def test_a_fit_never_reports_a_negative_fixed_cost():
    """Seconds per sample growing with spp (Mitsuba's, slightly): a free line's intercept goes
    negative; the fit then goes through 0 and reports no fixed cost, its slope near the points'."""
    pts = [{"x": x, "t": x * (0.007 + 2e-6 * x)} for x in (93, 185, 463)]
    free_b, free_a = np.polyfit([p["x"] for p in pts], [p["t"] for p in pts], 1)
    assert free_a < 0  # what the old unweighted fit printed
    a, b = linear_fit(pts)
    assert a == 0.0 and 0.007 < b < 0.007 + 2e-6 * 463


def test_headline_ranges_pair_the_runs_by_repeat_index():
    # uniform's repeat 1 is 10% slower, tolfarm's is not: the per-repeat ratios are 1 and 1 / 1.1
    u = _curve([10, 20, 40], a=0.0, b=0.01, k=0.02, jitter=(1.0, 1.1, 1.0))
    t = _curve([10, 20, 40], a=0.0, b=0.005, k=0.02)
    assert [c[0]["t"] for c in repeat_curves(u)] == pytest.approx([0.1, 0.11, 0.1])
    lo, hi, n = summary.ratio_range(t, u)
    assert n == 3 and lo == pytest.approx(0.5 / 1.1) and hi == pytest.approx(0.5)
    h = summary.headline({"name": "s", "size": [100, 100], "curves": {"tolfarm": t, "uniform": u}})
    assert h["tol_over_uniform"] == pytest.approx(0.5) and h["tol_over_uniform_range"] == (lo, hi, 3)
    assert summary.with_range(0.5, (lo, hi, 3)) == "0.500 (0.455-0.500)"
    assert summary.ratio_range(t[:1], u) is None  # one point: no time to 1e-3 in any repeat
    single = _curve([10, 20, 40], a=0.0, b=0.01, k=0.02, runs=1)
    assert summary.ratio_range(single, single) is None  # one repeat is no range


def _scene():
    u = _curve([3, 6, 14], a=0.010, b=0.003, k=0.0115)
    m = _curve([60, 120, 300], a=0.0, b=0.0038, k=0.25)
    t = _tolfarm([4e-3, 2e-3, 7e-4], lambda tol: 0.06 + 0.05 * (7e-4 / tol) ** 0.5, 0.034, 0.022)
    return {"name": "m", "size": [100, 100], "curves": {"uniform": u, "mitsuba_llvm": m, "tolfarm": t}}


def test_why_multiplies_out_to_the_headline_and_asserts_nothing_unmeasured():
    sc = _scene()
    h = summary.headline(sc)
    w = summary.why(sc)
    factors = [float(w.split(f"{name} ")[1].split()[0]) for name in
               ("throughput", "per-sample error", "fixed cost", "residual", "method")]
    assert np.prod(factors) == pytest.approx(h["tol_over_llvm"], rel=0.01)  # printed to 3 digits
    assert factors[0] == pytest.approx(0.003 / 0.0038, rel=0.01)  # uniform's seconds per spp over llvm's
    assert factors[1] == pytest.approx(0.0115 / 0.25, rel=0.01)
    assert factors[3] == pytest.approx(1.0, abs=0.02)  # straight lines: only log-log interpolation is missed
    assert "envmap" not in w and "sun" not in w and "sky" not in w
    assert "fixed latency" in w and "4 camera samples per pixel at every tolerance" in w


def test_diagnosis_gains_are_the_headlines_times_to_1e3():
    sc = _scene()
    d, h = summary.diagnosis(sc), summary.headline(sc)
    assert d["total_gain"] == pytest.approx(1 / h["tol_over_uniform"])
    assert d["pilot_share"] == pytest.approx(0.034 / sc["curves"]["tolfarm"][-1]["t"])
    assert d["fixed_s"] == pytest.approx(0.056) and d["pilot_spp"] == 4
    note = summary.latency_note(d, h["t"]["uniform"])
    assert "pilot + scheduling take 0.056 s" in note
    quiet = {**d, "fixed_share": 0.1, "fixed_s": 0.001}
    assert summary.latency_note(quiet, h["t"]["uniform"]) == ""


def test_every_figure_states_its_own_run_count():
    sc = _scene()
    sc["curves"]["mitsuba_scalar"] = _curve([40, 90], a=0.0, b=0.01, k=0.3, runs=1)
    data = {"config": {"mode": "full", "variance_spp": 256}, "scenes": [sc, {**_scene(), "name": "n"}],
            "scaling": {"farm": {"workers": {"1": {"times": [1, 2, 3]}}, "local": {"times": [1, 2, 3]}},
                        "resolution": [{"size": 256, "uniform_times": [1, 2, 3], "tolfarm_times": [1, 2, 3]},
                                       {"size": 1024, "uniform_times": [1, 2, 3], "tolfarm_times": [1, 2]}],
                        "triangles": [{"uniform_times": [1, 2, 3]}]}}
    runs = machine.figure_runs(data)
    assert runs["error_n"] == 3 and "median of 3 runs" in machine.footer(data, runs["error_n"])
    assert runs["error_m"] == "Timings: median of 1-3 runs per point"
    assert "one run" in machine.footer(data, 1) and "median" not in machine.footer(data, 1)
    assert "one run" in runs["cost"] and runs["variance"].startswith("No timings")
    assert "256 fresh camera samples" in runs["variance"] and runs["references"] == "No timings"
    assert "No timings" in runs["calibration"]
    s = runs["scaling"]
    assert "3 / 2 at 1024^2" in s and "Embree builds one run" in s and "farm median of 3 jobs" in s
    for fig in ("cost", "rates", "variance", "calibration", "references"):
        assert "median" not in machine.footer(data, runs[fig])


def test_shares_and_standard_errors_keep_their_digits():
    assert summary.pct(0.005) == "0.5%" and summary.pct(0.29) == "29%" and summary.pct(0.0) == "0%"
    assert summary.pct(0.00024) == "0.024%"
    assert markdown._pm(0.9998194, 5.03e-5) == "0.999819 +- 0.000050"
    assert markdown._pm(1.00161, 0.00141) == "1.0016 +- 0.0014"
    assert markdown._rmse(0.0) == "< ref noise" and markdown._rmse(0.0143) == "0.0143"


def test_rmse_concentration_counts_the_few_pixels_it_is_made_of():
    ref = scenes.Reference(image=np.full((20, 20, 3), 0.5), var=np.zeros((20, 20, 3)), renderer="t", seconds=0.0)
    img = ref.image + 0.01
    img[2, 3] += 1.0  # one pixel on an emitter's edge, far off
    seen = np.zeros((20, 20), bool)
    seen[2, 2:5] = True
    edge = np.zeros((20, 20), bool)
    edge[2, 3] = True
    c = scenes.error_concentration(img, ref, seen, edge)
    assert c["pixels"] == 1 and c["emitter_edge"] == 1 and c["see_emitter"] == 1
    note = markdown.edge_note({"rmse_pixels": {**c, "tolerance": 7e-4, "sky": False}})
    assert note.startswith("RMSE here is dominated by a few emitter-edge pixels") and "1 pixel (0.2%" in note
    assert markdown.edge_note({}) == ""
