"""renderer.warmup: the tiny job a worker renders before its first task."""
import numpy as np

from renderer.warmup import warm_up


def test_warm_up_renders_both_light_transport_settings():
    out = warm_up()
    assert out["seconds"] > 0
    assert len(out["images"]) == 2  # with and without next-event estimation
    for img in out["images"]:
        assert img.shape == (4, 4, 3)
        assert np.all(np.isfinite(img))
        # every pixel sees the lit floor or the constant 0.2 sky: nothing may come out black
        assert np.all(img.mean(axis=2) > 0.01)


# Run in a fresh process: a dispatcher's signatures are the ones that process called (loaded from
# the cache or compiled), so this process's other tests cannot hide a kernel the warm-up misses.
NO_NEW_KERNELS = r"""
import importlib, json, pkgutil, sys

from numba.core.registry import CPUDispatcher

import renderer
from renderer.budget import Tolerance
from renderer.geometry import compile_scene
from renderer.job import JobSettings
from renderer.local import render_to_tolerance
from renderer.scene import load_scene
from renderer.tracer import TraceSettings
from renderer.warmup import warm_up

modules = [importlib.import_module("renderer." + m.name) for m in pkgutil.iter_modules(renderer.__path__)]


def signatures():
    return {f"{m.__name__}.{k}": {str(s) for s in v.signatures} for m in modules for k, v in vars(m).items()
            if isinstance(v, CPUDispatcher) and v.__module__ == m.__name__}


warm_up()
warm = signatures()
for name, size, mode, value, nee in json.loads(sys.argv[1]):
    doc = json.load(open(f"examples/{name}.json"))
    doc["camera"].update(width=size, height=size)
    render_to_tolerance(compile_scene(load_scene(doc)), JobSettings(tolerance=Tolerance(mode=mode, value=value)),
                        seed=0, trace=TraceSettings(max_depth=doc.get("max_depth", 8), nee=nee))
new = {k: sorted(v - warm.get(k, set())) for k, v in signatures().items() if v - warm.get(k, set())}
print(json.dumps(new))
"""


def test_after_the_warm_up_a_render_to_a_tolerance_compiles_nothing():
    """tolfarm render and the workers load every kernel in warm_up, before the progress bar or the
    first lease: a job of any mode then adds no kernel, nor a kernel's signature (read-only
    arrays, say), of its own. Before, the first Cornell image_relmse render said "loading the
    renderer's kernels ... 0.3 s" and then compiled for ~20 s in its pilot and scheduling: the
    sparse round's kernels, the pixel modes' verification, pooling and rate tightening, the
    second round's read-only arrays, Embree's packets outside the tracer."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[2]
    jobs = [("cornell", 64, "image_relmse", 0.004, True),  # the sparse round (brute-force corner rays), 2 rounds
            ("mountain_low", 64, "image_relmse", 0.001, True),  # its corner rays through Embree's packets
            ("cornell", 32, "pixel_absolute", 0.01, True),
            ("cornell", 32, "pixel_relative", 0.05, True),
            ("cornell", 32, "pixel_relative", 0.1, False)]
    out = subprocess.run([sys.executable, "-c", NO_NEW_KERNELS, json.dumps(jobs)], cwd=repo, capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    new = json.loads(out.stdout.strip().splitlines()[-1])
    assert new == {}, f"kernels compiled after the warm-up: {sorted(new)}"
