"""The farm's process commands: `tolfarm worker --concurrency N` and `tolfarm up`, with signals."""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import signal
import subprocess
import threading
import time

import httpx
import pytest
from conftest import PYTHON, child_env, free_port, stop, wait_for

from service import keys


def heartbeats(r) -> list[dict]:
    return [json.loads(v) for v in r.hgetall(keys.WORKERS).values()]


@pytest.mark.timeout(120)
def test_worker_pool_starts_n_processes_and_stops_on_sigterm(redis_url, r):
    proc = subprocess.Popen([PYTHON, "-m", "service", "worker", "--redis", redis_url,
                             "--concurrency", "2"], env=child_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        beats = wait_for(lambda: len(heartbeats(r)) == 2 and heartbeats(r), 60, 0.2, "2 heartbeats")
        assert len({b["pid"] for b in beats}) == 2 and proc.pid not in {b["pid"] for b in beats}
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20) == 0
        assert {b["state"] for b in heartbeats(r)} == {"stopped"}
    finally:
        stop(proc)


@pytest.mark.timeout(150)
def test_worker_pool_restarts_a_child_that_died(redis_url, r):
    """A task that crashes its process (here: SIGKILL from outside) costs a child, not the
    pool's capacity: the parent starts a new one, and still stops cleanly on SIGTERM."""
    import os

    r.delete(keys.WORKERS)
    proc = subprocess.Popen([PYTHON, "-m", "service", "worker", "--redis", redis_url,
                             "--concurrency", "2"], env=child_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        beats = wait_for(lambda: len(heartbeats(r)) == 2 and heartbeats(r), 60, 0.2, "2 heartbeats")
        first = {b["pid"] for b in beats}
        victim = sorted(first)[0]
        os.kill(victim, signal.SIGKILL)
        new = wait_for(lambda: {b["pid"] for b in heartbeats(r)
                                if b["state"] != "stopped"} - first, 60, 0.2, "a restarted child")
        assert len(new) == 1 and proc.poll() is None
        # the dead child's heartbeat says so (it read 'busy' or 'starting', then 'lost' for an hour)
        (dead,) = [b for b in heartbeats(r) if b["pid"] == victim]
        assert dead["state"] == "crashed" and dead["crash"].endswith("killed by SIGKILL"), dead
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0
    finally:
        stop(proc)


def test_the_pool_marks_a_dead_childs_heartbeat_crashed_not_lost(redis_url, r):
    """CrashReport (what the pool runs when a child dies) on a real Redis: the dead consumer's
    heartbeat says 'crashed' and how, leaves the live set (the queue window), and GET /v1/workers
    keeps it 'crashed' past WORKER_LOST_AFTER, where it aged into 'lost'; its neighbours (pid
    412 is not pid 41) are untouched."""
    import socket

    from service.jobs import JobStore
    from worker.main import CrashReport
    from worker.queue import Queue

    class Clock:
        def __init__(self, t):
            self.t = t

        def now(self):
            return self.t

    host = socket.gethostname()
    Queue(r, "test").ensure_groups()
    for pid in (41, 412):
        Queue(r, f"{host}:{pid}:aa", clock=Clock(1000.0)).heartbeat(json.dumps(
            {"host": host, "pid": pid, "state": "busy", "job": "j", "task": "f0", "last_heartbeat": 1000.0,
             "started": 990.0, "tiles_done": 3}))
    CrashReport(redis_url, keys.LEASE_MS)(41, -signal.SIGSEGV)
    later = {w["name"]: w for w in JobStore(r, clock=Clock(1000.0 + keys.WORKER_LOST_AFTER + 1)).workers()}
    dead, other = later[f"{host}:41:aa"], later[f"{host}:412:aa"]
    assert dead["state"] == "crashed" and dead["crash"] == f"pid 41 on {host} killed by SIGSEGV"
    assert dead["tiles_done"] == 3 and other["state"] == "lost"
    assert r.zscore(keys.WORKERS_LIVE, f"{host}:41:aa") is None
    assert r.zscore(keys.WORKERS_LIVE, f"{host}:412:aa") is not None


def _alive(pid: int) -> bool:
    """Whether pid runs (a zombie, not reaped by a container's init, counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.timeout(120)
def test_the_pool_children_stop_when_its_parent_is_killed(redis_url, r):
    """kill -9 of the pool's parent cannot be forwarded: each child notices it was orphaned
    (keys.PARENT_POLL_S) and stops as on SIGTERM (heartbeat "stopped", process gone)."""
    r.delete(keys.WORKERS)
    proc = subprocess.Popen([PYTHON, "-m", "service", "worker", "--redis", redis_url,
                             "--concurrency", "2"], env=child_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    children: set[int] = set()
    try:
        beats = wait_for(lambda: len(heartbeats(r)) == 2 and heartbeats(r), 60, 0.2, "2 heartbeats")
        children = {b["pid"] for b in beats}
        proc.kill()
        proc.wait(10)
        wait_for(lambda: not any(_alive(p) for p in children), 10 * keys.PARENT_POLL_S + 10, 0.2,
                 "the orphaned children to exit")
        assert {b["state"] for b in heartbeats(r)} == {"stopped"}
    finally:
        stop(proc)
        for pid in children:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)


@pytest.mark.timeout(120)
def test_worker_command_reports_bad_arguments_in_one_line():
    out = subprocess.run([PYTHON, "-m", "service", "worker", "--redis", "http://x",
                          "--concurrency", "1"], env=child_env(), capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 2 and "redis://" in out.stderr and "Traceback" not in out.stderr


@pytest.mark.timeout(120)
def test_up_starts_a_whole_farm_and_ctrl_c_stops_it():
    port = free_port()
    proc = subprocess.Popen([PYTHON, "-m", "service", "up", "--port", str(port), "--workers", "1"],
                            env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True)
    try:
        def ready():
            try:
                return httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=1).status_code == 200
            except httpx.TransportError:
                return proc.poll() is not None and pytest.fail(proc.stdout.read().decode())

        wait_for(ready, 60, 0.2, "tolfarm up's API")
        workers = wait_for(lambda: httpx.get(f"http://127.0.0.1:{port}/v1/workers").json()["workers"],
                           60, 0.2, "a worker heartbeat")
        assert len(workers) == 1
        proc.send_signal(signal.SIGINT)  # what Ctrl-C sends to the foreground process
        assert proc.wait(30) == 0
        with pytest.raises(httpx.TransportError):
            httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1)
    finally:
        stop(proc)


def test_the_pool_kills_a_child_still_running_after_the_grace():
    from worker.main import _join_or_kill
    quick = mp.get_context("fork").Process(target=time.sleep, args=(0.1,))
    stuck = mp.get_context("fork").Process(target=time.sleep, args=(60,))
    quick.start()
    stuck.start()
    t0 = time.monotonic()
    _join_or_kill([quick, stuck], 1.0)
    assert time.monotonic() - t0 < 10
    assert quick.exitcode == 0 and stuck.exitcode == -signal.SIGKILL


def test_a_stop_during_the_kernels_loading_returns_at_once():
    from worker.main import _warm_up_unless_stopped
    assert _warm_up_unless_stopped(threading.Event()) > 0  # loads (and here, warms) the kernels
    stop = threading.Event()
    stop.set()
    t0 = time.monotonic()
    assert _warm_up_unless_stopped(stop) is None
    assert time.monotonic() - t0 < 1.0


def test_a_worker_loading_its_kernels_heartbeats_as_starting(r, monkeypatch):
    """On a cold numba cache the warm-up is a minute or more; a worker beat for the first time
    after it, so tolfarm workers said '0 workers' and tolfarm_workers nothing all that time
    (tolfarm up on a fresh checkout). It beats "starting" meanwhile."""
    import renderer.warmup
    from service.jobs import JobStore
    from worker.loop import Worker
    from worker.main import _warm_up_unless_stopped

    loaded = threading.Event()
    monkeypatch.setattr(renderer.warmup, "warm_up", lambda: loaded.wait(30) and {"seconds": 0.5})
    r.delete(keys.WORKERS, keys.WORKERS_LIVE)
    w = Worker(r)
    out: list = []
    th = threading.Thread(target=lambda: out.append(_warm_up_unless_stopped(threading.Event(), beat=w.heartbeat)))
    th.start()
    try:
        seen = wait_for(lambda: {s["name"]: s for s in JobStore(r).workers()}.get(w.consumer), 5, 0.05,
                        "a heartbeat during the warm-up")
        assert seen["state"] == "starting" and r.zscore(keys.WORKERS_LIVE, w.consumer) is not None
        time.sleep(keys.HEARTBEAT_INTERVAL + 0.5)  # the warm-up goes on: so do the heartbeats
        again = {s["name"]: s for s in JobStore(r).workers()}[w.consumer]
        assert again["last_heartbeat"] > seen["last_heartbeat"] and again["state"] == "starting"
    finally:
        loaded.set()
        th.join(10)
    assert out == [0.5]


@pytest.mark.timeout(120)
def test_a_worker_is_on_the_farm_before_its_kernels_are_loaded(redis_url, r, tmp_path):
    """The process's heartbeat starts before its warm-up (its `started` precedes the warm-up's
    'kernels loaded' line)."""
    from datetime import datetime
    r.delete(keys.WORKERS)
    log = tmp_path / "worker.log"
    with open(log, "wb") as err:
        proc = subprocess.Popen([PYTHON, "-m", "service", "worker", "--redis", redis_url, "--concurrency", "1"],
                                env=child_env(), stdout=subprocess.DEVNULL, stderr=err)
    try:
        loaded = wait_for(lambda: next((json.loads(line) for line in log.read_text().splitlines()
                                        if "kernels loaded" in line), None), 90, 0.1, "the warm-up's end")
        beat = wait_for(lambda: heartbeats(r), 10, 0.05, "a heartbeat")[0]
        assert beat["started"] < datetime.fromisoformat(loaded["ts"].replace("Z", "+00:00")).timestamp()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20) == 0
    finally:
        stop(proc)


@pytest.mark.timeout(120)
def test_a_burst_of_stop_signals_stops_the_pool_at_once(redis_url, r, tmp_path):
    """Ctrl-C on `tolfarm worker --concurrency 2` (or `tolfarm up`) gives each child the terminal's
    SIGINT and the parent's SIGTERM within a millisecond. The handler that set the stop Event
    itself could run inside another such handler's Event.set(), whose lock it then waited on for
    ever: 1 stop in 5 of an idle pool left a child hung until the parent killed it 10 s later
    ("still running 10 s after the stop: killing it"), exit code 1; mid-task its task waited for
    its lease. Here a burst of signals per child, then the parent's."""
    r.delete(keys.WORKERS)
    log = tmp_path / "pool.log"  # a file, not a pipe: each signal writes a line
    proc = subprocess.Popen([PYTHON, "-m", "service", "worker", "--redis", redis_url, "--concurrency", "2"],
                            env=child_env(), stdout=subprocess.DEVNULL, stderr=log.open("w"))
    try:
        # serving: a child still loading its kernels exits at once on the first signal
        beats = wait_for(lambda: [b for b in heartbeats(r) if b["state"] == "idle"] if len(heartbeats(r)) == 2
                         and {b["state"] for b in heartbeats(r)} == {"idle"} else None, 60, 0.2, "2 idle workers")
        pids = {b["pid"] for b in beats}
        for _ in range(200):  # spread out, so that some land inside another handler's work
            for pid in pids:
                os.kill(pid, signal.SIGINT)
                os.kill(pid, signal.SIGTERM)
            time.sleep(0.0005)
        proc.send_signal(signal.SIGTERM)
        t = time.monotonic()
        assert proc.wait(keys.WORKER_STOP_S + 10) == 0
        err = log.read_text()
        assert "still running" not in err, err
        assert time.monotonic() - t < keys.WORKER_STOP_S / 2, err
        assert err.count("stopped after 0 tasks") == 2, err
    finally:
        stop(proc)


def test_a_stop_signal_landing_inside_the_stop_events_own_lock_does_not_wait_on_it():
    """A signal handler runs between two bytecodes of its thread, also inside an Event.set() or
    .wait() that holds the Event's lock: the handler tolfarm worker installs takes no lock there
    (it set the Event itself, and a second signal inside the first one's Event.set() hung a pool's
    child: test_a_burst_of_stop_signals_stops_the_pool_at_once)."""
    from worker.main import _on_stop_signals

    stop = threading.Event()
    before = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        handler = _on_stop_signals(lambda signum: stop.set())
        assert signal.getsignal(signal.SIGTERM) is handler and signal.getsignal(signal.SIGINT) is handler
        returned = threading.Event()

        def interrupted():
            with stop._cond:  # where the main thread is inside Event.set() or .wait()
                handler(signal.SIGTERM, None)
            returned.set()

        threading.Thread(target=interrupted, daemon=True).start()
        assert returned.wait(5), "the handler waited for the lock of the code it interrupted"
        assert stop.wait(5)
    finally:
        for s, h in before.items():
            signal.signal(s, h)
