"""bench/report: the speed-against-error report of issue 6 (`python -m bench.report [--quick]`).

Modules: scenes (scenes, references, metric), curves (error-time sweeps, calibration, cost),
mitsuba_adapter / mitsuba_child (the Mitsuba 3 peer), scaling (farm, resolution, triangles),
machine (cores, versions, load), summary (headline and goals), plots, markdown.
"""
