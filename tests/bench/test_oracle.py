"""bench/report/oracle.py: the big pilot's plan rendered in one round, and its gain read off uniform's curve."""
import numpy as np

from bench.efficiency_model import model_study
from bench.report import oracle, scenes


def test_the_big_pilots_plan_renders_its_n_and_its_error_falls_with_a_tighter_plan():
    """Each run renders exactly the plan's camera samples (its N in one round: the image's
    sample counts), times and relMSEs are finite and positive, and the plan for a 4x tighter
    target reaches a lower error (against a 256-spp uniform render of the same 16^2 box)."""
    sc = scenes.load("cornell", size=(16, 16))
    sums = scenes.uniform_sums(sc, 256, 99)
    ref = scenes.Reference(sums.image().reshape(16, 16, 3), (sums.variance_rgb() / 256).reshape(16, 16, 3),
                           "tolfarm uniform, 256 spp", 0.0, 256)
    got = {}
    for target in (4e-3, 1e-3):
        _, best, _, _ = model_study(sc.compiled, 16, 16, sc.trace, target, truth_spp=16)
        o = oracle.runs(sc, ref, best, repeats=2)
        assert o["camera_samples"] == int(best.N.sum()) and len(o["times"]) == len(o["relmse"]) == 2
        assert all(t > 0 for t in o["times"]) and all(np.isfinite(o["relmse"])) and o["rays"] > 0
        got[target] = o["e"]
    assert got[1e-3] < got[4e-3]


def test_the_gain_is_uniforms_time_at_the_oracles_error_over_its_time():
    uni = [{"x": 1, "t": 0.01, "e": 2e-3}, {"x": 4, "t": 0.04, "e": 5e-4}]
    tu, g = oracle.gain({"t": 0.005, "e": 1e-3}, uni)
    assert abs(tu - 0.02) < 1e-12 and abs(g - 4.0) < 1e-9
    assert oracle.gain(None, uni) is None and oracle.gain({"t": 1.0, "e": 0.0}, uni) is None
    assert oracle.gain({"t": 1.0, "e": 1e-9}, uni) is None  # beyond what the curve reaches
