"""bench/report's derived numbers on made-up curves: the figures' run counts. (No rendering,
no matplotlib.)"""
from bench.report import machine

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


def _scene():
    u = _curve([3, 6, 14], a=0.010, b=0.003, k=0.0115)
    m = _curve([60, 120, 300], a=0.0, b=0.0038, k=0.25)
    t = _tolfarm([4e-3, 2e-3, 7e-4], lambda tol: 0.06 + 0.05 * (7e-4 / tol) ** 0.5, 0.034, 0.022)
    return {"name": "m", "size": [100, 100], "curves": {"uniform": u, "mitsuba_llvm": m, "tolfarm": t}}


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
