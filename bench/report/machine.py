"""What the report ran on: cores, CPU model, versions, and how busy other processes kept the machine.

The load is measured, not guessed: /proc/stat's busy CPU time over the run minus this process's and
its children's CPU time is what other processes used, in cores (0 = the machine was ours alone).
"""
from __future__ import annotations

import os
import platform
import resource
import subprocess
import time
from importlib import metadata


def _busy_jiffies() -> float:
    with open("/proc/stat") as fh:
        f = [float(x) for x in fh.readline().split()[1:]]
    idle = f[3] + (f[4] if len(f) > 4 else 0.0)
    return sum(f[:8]) - idle


def _own_cpu() -> float:
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


class LoadMeter:
    def __init__(self):
        self.t0, self.busy0, self.own0 = time.time(), _busy_jiffies(), _own_cpu()
        self.loadavg0 = os.getloadavg()

    def elapsed(self) -> float:
        return time.time() - self.t0

    def result(self) -> dict:
        hz = os.sysconf("SC_CLK_TCK")
        wall = max(self.elapsed(), 1e-9)
        busy = (_busy_jiffies() - self.busy0) / hz
        own = _own_cpu() - self.own0
        return {"wall_s": wall, "cores_busy_total": busy / wall, "cores_busy_report": own / wall,
                "cores_busy_others": max(busy - own, 0.0) / wall,
                "loadavg_start": self.loadavg0, "loadavg_end": os.getloadavg()}


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def _version(pkg: str) -> str:
    try:
        return metadata.version(pkg)
    except metadata.PackageNotFoundError:
        return "not installed"


def source_commit(root) -> str:
    """HEAD of the checkout the code runs from, '+dirty' when the measured packages have edits."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                              check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "renderer", "service", "worker"], cwd=root,
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown (not a git checkout; pass --source-commit)"
    return head + ("+dirty" if dirty else "")


def describe(load: LoadMeter | None, mitsuba_versions: dict | None) -> dict:
    cores = len(os.sched_getaffinity(0))
    out = {"cores": cores, "cpu": _cpu_model(), "python": platform.python_version(),
           "os": platform.platform(terse=True),
           "versions": {p: _version(p) for p in ("numpy", "numba", "embreex", "matplotlib")},
           "load": load.result() if load else {}}
    if mitsuba_versions:
        out["versions"].update({k: v for k, v in mitsuba_versions.items() if k in ("mitsuba", "drjit", "libllvm")})
    return out


def footer(data: dict, runs: int | str) -> str:
    """The figure's stamp: machine, versions, load, and how its timings were measured, which
    differs by figure: `runs` is how many runs each timing is the median of, or a phrase for a
    figure whose parts differ or that has no timing."""
    m = data.get("machine") or {}
    v = m.get("versions", {})
    if isinstance(runs, int):
        runs = "Timings: one run" if runs == 1 else f"Timings: median of {runs} runs"
    others = m.get("load", {}).get("cores_busy_others")
    load = f"; other processes kept {others:.1f} cores busy on average" if others is not None else ""
    mode = data.get("config", {}).get("mode", "?")
    ver = ", ".join(f"{k} {val}" for k, val in v.items())
    return (f"{mode.upper()} run {data.get('started', '')}: {m.get('cores', '?')} cores, {m.get('cpu', '?')}, "
            f"Python {m.get('python', '?')}, {ver}. {runs}{load}.")


def _span(ns) -> str:
    ns = sorted(set(ns))
    return "?" if not ns else str(ns[0]) if len(ns) == 1 else f"{ns[0]}-{ns[-1]}"


def figure_runs(data: dict) -> dict[str, int | str]:
    """footer's `runs` for every figure, from the runs the results hold (run.write)."""
    scs = data.get("scenes", [])
    out: dict[str, int | str] = {}
    for sc in scs:
        ns = {len(p["times"]) for c in sc["curves"].values() for p in c or []}
        out[f"error_{sc['name']}"] = ns.pop() if len(ns) == 1 else f"Timings: median of {_span(ns)} runs per point"
    tol = [len(p["times"]) for sc in scs for p in sc["curves"].get("tolfarm") or []]
    seeds = [c["seeds"] for sc in scs for c in sc.get("pixel_modes", []) if c.get("seeds")]
    out["calibration"] = (f"No timings; errors of {_span(tol)} runs per image_relmse tolerance"
                          + (f", {_span(seeds)} per pixel-mode tolerance" if seeds else ""))
    vspp = data.get("config", {}).get("variance_spp")
    out["variance"] = ("No timings; per scene one run's plan (the tolerance nearest 1e-3), its Var[F] measured over "
                       + (f"{vspp} " if vspp else "") + "fresh camera samples per pixel")
    out["cost"] = "Timings: one run per scene (the tolerance nearest 1e-3)"
    out["rates"] = "No timings; one run per scene (the tolerance nearest 1e-3)"
    out["references"] = "No timings"
    s = data.get("scaling") or {}
    parts = []
    if "workers" in s.get("farm", {}):
        f = s["farm"]
        parts.append(f"farm median of {_span(len(w['times']) for w in [*f['workers'].values(), f['local']])} jobs")
    if s.get("resolution"):
        parts.append("resolution, runs per median (uniform / tolfarm): " + ", ".join(
            f"{len(r['uniform_times'])} / {len(r['tolfarm_times'])} at {r['size']}^2" for r in s["resolution"]))
    if s.get("triangles"):
        parts.append(f"triangle count: renders median of {_span(len(r['uniform_times']) for r in s['triangles'])} "
                     "runs, Embree builds one run")
    out["scaling"] = "Timings: " + "; ".join(parts) if parts else "Timings: none"
    return out
