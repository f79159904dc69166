"""`tolfarm worker`: N worker processes (one per core by default) against one Redis.

Each process is an independent consumer (its own name, its own leases). The parent forwards SIGTERM
and SIGINT to its children and waits for them (killing one still running keys.WORKER_STOP_S
later); a child that receives either finishes or hands back its task at its next checkpoint and
exits 0, or at once if it is still loading its kernels. A child whose parent died without a word
(SIGKILL) notices within keys.PARENT_POLL_S and stops the same way, so no orphan keeps taking
tasks. A child that dies otherwise (a task that crashes its process) is restarted, so a poison task costs its deliveries, not the pool's workers; the tasks
it held are marked as having crashed it and are reclaimable at once (CrashReport).
"""
from __future__ import annotations

import logging
import multiprocessing as mp
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable

import redis

from service import keys
from service.logging_setup import configure, log_context
from service.redis_conn import REDIS_DOWN, connect

log = logging.getLogger("tolfarm.worker")


def serve(redis_url: str, lease_ms: int = keys.LEASE_MS, max_tasks: int | None = None,
          idle_exit: float | None = None, parent_pid: int | None = None) -> int:
    """Run one worker in this process until SIGTERM/SIGINT, or until the process parent_pid (its
    pool's parent, if given) is no longer its parent. Returns the exit code."""
    from worker.loop import Worker  # imports numba and Embree: only in the process that renders

    stop = threading.Event()

    def on_signal(signum):
        log.info("signal %d: stopping after handing back the current task", signum)
        stop.set()

    _on_stop_signals(on_signal)
    if parent_pid is not None:
        threading.Thread(target=_stop_when_orphaned, args=(parent_pid, stop), name="parent-watch",
                         daemon=True).start()
    from service.settings import Settings

    r = connect(redis_url)
    settings = Settings(redis_url=redis_url)
    if settings.fault_crash_seed is not None:  # tests only (service/settings.py)
        from worker.faults import install_crash_fault

        install_crash_fault(settings.fault_crash_seed)
        log.warning("FAULT INJECTION: tasks of jobs with seed %d crash this worker",
                    settings.fault_crash_seed)
    # TOLFARM_RETENTION: the jobs this worker finishes (done, or failed by a dead-lettered task)
    # expire after the same retention as those the API finishes (cancelled).
    worker = Worker(r, stop=stop, lease_ms=lease_ms, retention=settings.retention)
    # heartbeats ("starting") through the warm-up: on a cold numba cache it is a minute or more,
    # and a worker silent until its first take read as no worker at all (tolfarm workers,
    # tolfarm_workers) while it was up and about to serve
    seconds = _warm_up_unless_stopped(stop, beat=worker.heartbeat)
    if seconds is None:
        log.info("signal during the kernels' loading: exiting (no lease taken yet)")
        worker.state = "stopped"
        worker.heartbeat()
        # not sys.exit: interpreter shutdown would wait on, or tear down under, the warm-up
        # thread's numba compilation; this process holds nothing to hand back
        _leave(0)
    log.info("kernels loaded in %.2f s", seconds)
    with log_context(worker=worker.consumer):  # on every line this process's main thread logs
        log.info("worker %s serving %s", worker.consumer, _redacted(redis_url))
        worker.run(max_tasks=max_tasks, idle_exit=idle_exit)
        log.info("worker %s stopped after %d tasks", worker.consumer, worker.tiles_done)
    return 0


def _on_stop_signals(act) -> Callable[[int, object], None]:
    """Call act(signum) for every SIGTERM and SIGINT, on a thread of its own; returns the handler.

    A Python signal handler runs in the main thread between two bytecodes of whatever that thread
    is doing, another handler included, so one that set a threading.Event itself could land
    inside an Event.set() or .wait() of that thread, which holds the Event's lock, and wait for
    that lock for ever. On Ctrl-C a pool's child gets the terminal's SIGINT and the parent's
    SIGTERM within a millisecond: 1 stop in 5 of an idle pool hung a child so (py-spy: on_signal
    -> Event.set -> notify_all -> on_signal -> Event.set) until the parent killed it 10 s later.
    The handler only writes the signal's number to a pipe (no lock); the thread reads it and acts."""
    r, w = os.pipe()
    os.set_blocking(w, False)

    def handler(signum, _frame):
        try:
            os.write(w, bytes([signum]))
        except BlockingIOError:  # the pipe is full: stops enough are on their way
            pass

    def watch():
        while True:
            for signum in os.read(r, 64):
                act(signum)

    threading.Thread(target=watch, name="stop-signals", daemon=True).start()
    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return handler


def _stop_when_orphaned(parent_pid: int, stop: threading.Event) -> None:
    """Set stop once this process's parent is no longer parent_pid (it died, SIGKILL included, and
    the process was re-parented): the worker then hands back its task at its next checkpoint and
    exits as on SIGTERM. Polled (keys.PARENT_POLL_S): portable, where PR_SET_PDEATHSIG is Linux's
    and fires on the death of the parent's thread that forked, not of the process."""
    while not stop.wait(keys.PARENT_POLL_S):
        if os.getppid() != parent_pid:
            log.warning("the pool's parent (pid %d) is gone: stopping after handing back the "
                        "current task", parent_pid)
            stop.set()


def _warm_up_unless_stopped(stop: threading.Event, beat: Callable[[], None] | None = None) -> float | None:
    """Load every kernel before the first lease is taken, not inside it (renderer/warmup.py), on
    a thread the main one watches: on a cold numba cache that is tens of seconds of compilation,
    which a stop signal must not have to wait for. beat() is called at once and every
    keys.HEARTBEAT_INTERVAL meanwhile. Returns the seconds, or None if stop was set first; an
    error of the warm-up is raised here."""
    from renderer.warmup import warm_up

    done: dict = {}

    def run() -> None:
        try:
            done["seconds"] = warm_up()["seconds"]
        except BaseException as exc:  # handed to the main thread, which raises it
            done["error"] = exc

    th = threading.Thread(target=run, name="warm-up", daemon=True)
    th.start()
    next_beat = 0.0
    while th.is_alive():
        if beat is not None and time.monotonic() >= next_beat:
            beat()
            next_beat = time.monotonic() + keys.HEARTBEAT_INTERVAL
        if stop.wait(0.1):
            return None
    if "error" in done:
        raise done["error"]
    return done["seconds"]


def _redacted(url: str) -> str:
    from service.settings import Settings

    return Settings(redis_url=url).redacted_url()


def _child(redis_url: str, lease_ms: int, parent_pid: int | None = None) -> None:
    configure()  # JSON lines on stderr (service/logging_setup.py)
    code = serve(redis_url, lease_ms, parent_pid=parent_pid)
    # stopped cleanly (task handed back, heartbeat says so): leave without the interpreter's
    # teardown of numba, LLVM and Embree's thread pool, which the pool would otherwise wait for
    _leave(code)


def _leave(code: int) -> None:
    """Flush the logs and standard streams, then end the process at once (os._exit)."""
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def run_pool(redis_url: str, concurrency: int | None = None, lease_ms: int = keys.LEASE_MS,
             supervise: bool = False) -> int:
    """Start `concurrency` worker processes (default: one per core) and wait for them all. One
    process renders in this one unless `supervise` (then a parent restarts it, as a pool's child,
    when a task kills it)."""
    n = concurrency or os.cpu_count() or 1
    if n == 1 and not supervise:
        configure()  # JSON lines on stderr (service/logging_setup.py)
        return serve(redis_url, lease_ms)
    configure()  # the pool's own lines (a child died, a crash reported) as JSON too
    ctx = mp.get_context("spawn")  # never fork a process that may hold numba/Embree/Redis state

    def child(i: int):
        return ctx.Process(target=_child, args=(redis_url, lease_ms, os.getpid()), name=f"worker-{i}")

    procs = [child(i) for i in range(n)]
    stopping = threading.Event()

    def forward(signum):
        stopping.set()
        for p in procs:
            if p.pid is not None:
                # SIGTERM, skipping a child that already exited: on Ctrl-C the terminal's SIGINT
                # reaches the children too, and one may be gone by now (os.kill would raise).
                p.terminate()

    _on_stop_signals(forward)
    for p in procs:
        p.start()
    _supervise(procs, child, stopping, CrashReport(redis_url, lease_ms))
    _join_or_kill(procs, keys.WORKER_STOP_S)
    return 0 if all(p.exitcode == 0 for p in procs) or stopping.is_set() else 1


def _join_or_kill(procs: list, grace_s: float) -> None:
    """Wait for every child; one still running grace_s after the stop is killed, so the pool
    never leaves a process behind (its task comes back after its lease)."""
    deadline = time.monotonic() + grace_s
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
    for i, p in enumerate(procs):
        if p.exitcode is None:
            log.warning("worker-%d (pid %s) still running %.0f s after the stop: killing it", i, p.pid, grace_s)
            p.kill()
            p.join()


def _supervise(procs: list, child, stopping: threading.Event, report=None) -> None:
    """Keep the pool at its size until a signal stops it: a child that died without being told
    to (exit code != 0: a task crashed its process) is reported (`report(pid, exitcode)`) and
    replaced after keys.WORKER_RESTART_S. Returns when stopping is set or every child exited by
    itself with 0."""
    while not stopping.is_set():
        if all(p.exitcode == 0 for p in procs):
            return
        for i, p in enumerate(procs):
            if p.exitcode not in (None, 0) and not stopping.is_set():
                log.warning("worker-%d (pid %s) died with exit code %s: restarting it", i, p.pid, p.exitcode)
                if report is not None:
                    report(p.pid, p.exitcode)
                procs[i] = child(i)
                procs[i].start()
        stopping.wait(keys.WORKER_RESTART_S)


class CrashReport:
    """What the pool does when a child died: the tasks it held are marked as having crashed their
    worker (the job's error will say so) and made reclaimable at once (Queue.record_crash).

    The child's consumer name starts with "host:pid:" (worker/loop.py's consumer_name); the pid is
    the dead child's own, just reaped, so no live process of this host can hold that prefix yet.
    Best effort: with Redis unreachable the tasks still come back after their lease."""

    def __init__(self, redis_url: str, lease_ms: int):
        self.redis_url, self.lease_ms = redis_url, lease_ms
        self.host = socket.gethostname()

    def __call__(self, pid: int, exitcode: int) -> None:
        from worker.queue import Queue

        how = (f"pid {pid} on {self.host} killed by {signal.Signals(-exitcode).name}" if exitcode < 0
               else f"pid {pid} on {self.host} exited with code {exitcode}")
        try:
            r = connect(self.redis_url, retries=1, timeout=2.0)
            try:
                q = Queue(r, "pool", lease_ms=self.lease_ms)
                q.mark_crashed(f"{self.host}:{pid}:", how)
                for stream, consumer, entry_id in q.held_by(f"{self.host}:{pid}:"):
                    if q.record_crash(stream, consumer, entry_id, how):
                        log.warning("task entry %s of %s: crashed its worker (%s)", entry_id, stream, how)
            finally:
                r.close()
        except (*REDIS_DOWN, redis.ResponseError) as exc:
            log.warning("could not report the crash of pid %s to Redis (%s): its tasks come back "
                        "after their lease", pid, exc)
