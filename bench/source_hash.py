"""What a cached reference render was made with: a short hash of renderer/'s sources.

Shared by bench/calibration.py (run as a script: `from source_hash import ...`) and bench/report
(`from bench.source_hash import ...`). A reference cached under it is never met by a renderer
that would render it differently (session 3's NEE fix brightened gap_room 3.9%, and a 48^2
reference from before it made the calibration bench report gap_room 1.5-3.7x under-delivered).
"""
from __future__ import annotations

import hashlib
from pathlib import Path

RENDERER = Path(__file__).resolve().parents[1] / "renderer"
# The error metric's modules: a reference is a uniform render (no pilot, no plan), so they cannot
# change it, and leaving them out keeps references cached while the metric is being worked on
# (the emitter outlines' rays floor the plan's statistics only).
METRIC = {"budget.py", "emitter_edges.py", "emitter_edges_kernel.py", "job.py", "local.py", "pilot.py", "pooling.py",
          "rates.py", "rates_kernel.py", "variance.py", "verify.py", "warmup.py"}


def renderer_hash() -> str:
    """Short hash of renderer/*.py (names and contents) but the error metric's modules."""
    h = hashlib.sha256()
    for path in sorted(p for p in RENDERER.glob("*.py") if p.name not in METRIC):
        h.update(path.name.encode() + path.read_bytes())
    return h.hexdigest()[:10]
