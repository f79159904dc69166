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


def footer(data: dict) -> str:
    m = data.get("machine") or {}
    v = m.get("versions", {})
    reps = data.get("config", {}).get("repeats", "?")
    others = m.get("load", {}).get("cores_busy_others")
    load = f"; other processes kept {others:.1f} cores busy on average" if others is not None else ""
    mode = data.get("config", {}).get("mode", "?")
    ver = ", ".join(f"{k} {val}" for k, val in v.items())
    return (f"{mode.upper()} run {data.get('started', '')}: {m.get('cores', '?')} cores, {m.get('cpu', '?')}, "
            f"Python {m.get('python', '?')}, {ver}. Timings: median of {reps} run(s){load}.")
