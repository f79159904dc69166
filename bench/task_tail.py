"""The final stage's tail split (renderer.job.JobSettings.split_tail) on and off, interleaved.

    python -m bench.task_tail [--jobs 31] [--scenes mountain_low:1e-3,mountain_high:1e-3,cornell:4e-3]

Each scene at 128^2 (the report's size), image_relmse at the given tolerance, the same seeds for
both settings, alternating job by job in one process; medians of the job's wall time and of its
final and verification stages (summary["times_s"]). The split changes which task renders which
samples, not the samples: both settings render the same plan with the same camera samples, so
they reach the same error (the image differs only in the order of its floating-point sums).
"""
from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

from bench.report import curves, scenes
from renderer.local import render_to_tolerance


def run(name: str, tol: float, jobs: int) -> dict:
    sc = scenes.load(name, 0.5)
    curves.warm(sc)
    base = curves.job_settings(sc, "image_relmse", tol)
    settings = {on: dataclasses.replace(base, split_tail=on) for on in (False, True)}
    for job in settings.values():  # the kernels loaded, the pools started
        render_to_tolerance(sc.compiled, job, 5, sc.trace)
    out = {on: {"job": [], "final": [], "verify": []} for on in settings}
    for r in range(jobs):
        for on, job in settings.items():
            t = time.perf_counter()
            res = render_to_tolerance(sc.compiled, job, 100 + r, sc.trace)
            out[on]["job"].append(time.perf_counter() - t)
            for k in ("final", "verify"):
                out[on][k].append(res.summary["times_s"][k])
    return {on: {k: statistics.median(v) for k, v in d.items()} for on, d in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--jobs", type=int, default=31)
    ap.add_argument("--scenes", default="mountain_low:1e-3,mountain_high:1e-3,cornell:4e-3")
    args = ap.parse_args()
    print(f"medians of {args.jobs} jobs per setting, interleaved; ms")
    print("| scene | tolerance | split | job | final stage | verification |")
    print("|---|---|---|---|---|---|")
    for item in args.scenes.split(","):
        name, tol = item.split(":")
        res = run(name, float(tol), args.jobs)
        for on in (False, True):
            m = res[on]
            print(f"| {name} | {tol} | {'on' if on else 'off'} | {m['job'] * 1e3:.2f} | {m['final'] * 1e3:.2f} "
                  f"| {m['verify'] * 1e3:.2f} |", flush=True)


if __name__ == "__main__":
    main()
