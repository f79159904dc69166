"""bench/strata_gain.py on a small image: the same tasks, strata on and off, figures sane."""
from __future__ import annotations

import math


def test_strata_gain_measures_one_plan_both_ways():
    from bench.strata_gain import measure

    r = measure("mountain_low", 1e-2, seeds=3, scale=0.125)
    assert r["tasks"] >= 1 and r["seeds"] == 3
    # the same tasks: the rays differ only by the stochastic rounding's draws
    assert abs(r["rays_ratio"] - 1.0) < 0.02
    assert math.isfinite(r["gain"]) and r["gain"] > 0
    assert math.isfinite(r["time_ratio"]) and r["time_ratio"] > 0
