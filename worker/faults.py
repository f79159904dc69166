"""Fault injection for the fault tests: a task that crashes its worker process. Off unless
TOLFARM_FAULT_CRASH_SEED is set (Settings.fault_crash_seed, documented there as test-only).

No valid scene crashes a worker (a kernel that did would be a bug to fix), yet the farm must survive
one that does: a segfault in a native library, an OOM kill. With the switch set, a worker sends
itself SIGKILL when it starts a task of a job with that seed, so nothing of the process runs
afterwards (no except, no finally, no atexit, no commit, no failure report), exactly as after a
segfault or an OOM kill. The switch is read once at worker start (worker/main.py) and wraps the
task handlers; without it this module is never imported.
"""
from __future__ import annotations

import logging
import os
import signal

from worker import handlers

log = logging.getLogger("tolfarm.worker")


def install_crash_fault(seed: int) -> None:
    """Make every task of a job whose seed is `seed` kill the worker process that starts it."""
    for kind, handler in list(handlers.HANDLERS.items()):
        handlers.HANDLERS[kind] = _crashing(handler, seed)


def _crashing(handler, seed: int):
    def run(ctx, d):
        if ctx.job(d.job_id).spec.seed == seed:
            log.warning("fault injection: task %s/%s crashes this worker (SIGKILL)", d.job_id, d.task_id)
            os.kill(os.getpid(), signal.SIGKILL)
        return handler(ctx, d)

    return run
