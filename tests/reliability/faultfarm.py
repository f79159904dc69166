"""A farm of real processes for the fault tests, each part of which a test can kill and restart:
its own redis-server (AOF on, fsync always, so a SIGKILLed Redis restarts with every acknowledged
write), the API (`tolfarm serve`) and workers (`tolfarm worker --concurrency 1`, so the pid a test
signals is the worker's own), all on loopback with a short lease.

Process output goes to log files in the farm's directory (a pipe nobody reads could fill and block a
process); `logs()` returns their tails for failure messages.
"""
from __future__ import annotations

import json
import signal
import subprocess
import time
from functools import lru_cache
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import PYTHON, child_env, free_port, reference_image, small_scene, start_redis, stop, wait_for

from service import keys
from service.assembly import merge_results
from service.jobs import JobStore
from service.redis_conn import connect

# Short enough that a reclaim costs the test ~2 s, long enough (3 renewals per lease) that a worker
# on a loaded 2-core machine does not lose leases it still holds.
LEASE_MS = 2500

# Finished jobs' keys expire after this long (seconds): long enough for every check of a test.
RETENTION = 600

# The job every fault test renders: 16 x 16 pixels in 4 pilot tiles of 64 pixels x 2048 samples
# (2 render chunks, ~0.2-0.5 s each, so a test catches a worker mid-tile), then 2048 final samples.
SPEC = {"spp": 4096, "pilot": {"spp": 2048}, "seed": 11, "tile_size": 8}
SIZE = 16


def job_body(**overrides) -> dict:
    return {"scene": small_scene(SIZE, SIZE), **SPEC, **overrides}


@lru_cache(maxsize=1)
def reference() -> np.ndarray:
    """The undisturbed image of SPEC (a direct in-process render of the same samples)."""
    return reference_image(small_scene(SIZE, SIZE), SPEC["spp"], SPEC["pilot"]["spp"], SPEC["seed"])


class Farm:
    def __init__(self, workdir: Path):
        self.dir = workdir
        self.redis_port, self.api_port = free_port(), free_port()
        self.redis_url = f"redis://127.0.0.1:{self.redis_port}/0"
        self.url = f"http://127.0.0.1:{self.api_port}"
        self.redis_proc: subprocess.Popen | None = None
        self.api_proc: subprocess.Popen | None = None
        self.workers: list[subprocess.Popen] = []
        self.stopped: set[int] = set()  # pids a test sent SIGSTOP (resumed before they are stopped)
        self.r = None

    # --- processes ---------------------------------------------------------------------------------
    def start_redis(self, *extra: str) -> None:
        self.redis_proc = start_redis(self.dir, self.redis_port, "--appendonly", "yes",
                                      "--appendfsync", "always", *extra)
        if self.r is None:
            self.r = connect(self.redis_url)

    def kill_redis(self) -> None:
        self.redis_proc.kill()
        self.redis_proc.wait(10)

    def _spawn(self, name: str, *args: str, env: dict[str, str] | None = None) -> subprocess.Popen:
        env = {**child_env(), **(env or {})}
        env["TOLFARM_LEASE_MS"] = str(LEASE_MS)
        env["TOLFARM_RETENTION"] = str(RETENTION)
        log = open(self.dir / f"{name}.log", "ab")
        try:
            return subprocess.Popen([PYTHON, "-m", "service", *args], env=env, stdout=log,
                                    stderr=subprocess.STDOUT)
        finally:
            log.close()

    def spawn_api(self) -> None:
        """Start `tolfarm serve` against this farm's Redis, without waiting for it (start_api waits)."""
        self.api_proc = self._spawn("api", "serve", "--redis", self.redis_url, "--port", str(self.api_port))

    def start_api(self) -> None:
        """Start the API (unless it is starting already) and wait until it reaches Redis."""
        if self.api_proc is None or self.api_proc.poll() is not None:
            self.spawn_api()
        wait_for(self._api_ready, 120, 0.1, "the API")

    def _api_ready(self) -> bool:
        if self.api_proc.poll() is not None:
            pytest.fail(f"the API exited with {self.api_proc.returncode}:\n{self.logs()}", pytrace=False)
        try:
            return httpx.get(self.url + "/readyz", timeout=1).status_code == 200
        except httpx.TransportError:
            return False

    def kill_api(self) -> None:
        self.api_proc.kill()
        self.api_proc.wait(10)

    def live_workers(self) -> list[subprocess.Popen]:
        return [w for w in self.workers if w.poll() is None]

    def ensure_workers(self, n: int = 2) -> list[subprocess.Popen]:
        """Start workers until n are alive, and wait until each serves (a heartbeat past its
        warm-up's 'starting')."""
        for i in range(n - len(self.live_workers())):
            self.workers.append(self._spawn(f"worker-{len(self.workers)}", "worker", "--redis",
                                            self.redis_url, "--concurrency", "1"))
        live = self.live_workers()
        wait_for(lambda: all(self.consumer(w) and json.loads(self.r.hget(keys.WORKERS, self.consumer(w)))["state"]
                             in keys.WORKER_SERVING for w in live), 120, 0.1, "worker heartbeats")
        return live

    def consumer(self, w: subprocess.Popen) -> str | None:
        """The consumer name of a worker process (from its heartbeat, which carries its pid)."""
        if w.poll() is not None:
            pytest.fail(f"worker {w.pid} exited with {w.returncode}:\n{self.logs()}", pytrace=False)
        for name, raw in self.r.hgetall(keys.WORKERS).items():
            beat = json.loads(raw)
            if beat["pid"] == w.pid and beat["state"] != "stopped":
                return name.decode()
        return None

    def pause(self, w: subprocess.Popen) -> None:
        w.send_signal(signal.SIGSTOP)
        self.stopped.add(w.pid)

    def resume(self, w: subprocess.Popen) -> None:
        w.send_signal(signal.SIGCONT)
        self.stopped.discard(w.pid)

    def close(self) -> None:
        for w in self.workers:
            if w.pid in self.stopped and w.poll() is None:
                w.send_signal(signal.SIGCONT)
        for p in [*self.workers, self.api_proc]:
            if p is not None:
                stop(p)
        if self.r is not None:
            self.r.close()
        if self.redis_proc is not None:
            self.redis_proc.kill()
            self.redis_proc.wait(10)

    def logs(self, lines: int = 30) -> str:
        out = []
        for f in sorted(self.dir.glob("*.log")):
            tail = f.read_text(errors="replace").splitlines()[-lines:]
            out.append(f"--- {f.name}\n" + "\n".join(tail))
        return "\n".join(out)

    # --- jobs --------------------------------------------------------------------------------------
    def submit(self, **overrides) -> str:
        resp = httpx.post(self.url + "/v1/jobs", json=job_body(**overrides), timeout=30)
        assert resp.status_code == 201, resp.text
        return resp.json()["id"]

    def job(self, job_id: str) -> dict:
        """The job hash as text (read from Redis: works while the API is down)."""
        return {k.decode(): v.decode() for k, v in self.r.hgetall(keys.job(job_id)).items()}

    def wait_finished(self, job_id: str, timeout: float = 180) -> dict:
        def finished():
            j = self.job(job_id)
            return j if j.get("state") in keys.TERMINAL else None

        try:
            return wait_for(finished, timeout, 0.1, f"job {job_id} to finish")
        except BaseException:
            print(self.logs())
            raise

    def tries(self, job_id: str) -> dict[str, int]:
        return {k.decode(): int(v) for k, v in self.r.hgetall(keys.job_tries(job_id)).items()}

    def busy(self, stream: str, tasks_prefix: str = "p", timeout: float = 60):
        """Wait for a task that a worker has started (pending, delivery counted) and not committed:
        returns (worker process, entry id, task id). Polls every 5 ms: a tile renders for ~0.2 s."""
        by_name = {self.consumer(w): w for w in self.live_workers()}

        def started():
            for p in self.r.xpending_range(stream, keys.GROUP, min="-", max="+", count=100):
                w = by_name.get(p["consumer"].decode())
                entry = self.r.xrange(stream, min=p["message_id"], max=p["message_id"])
                if w is None or not entry:
                    continue
                f = entry[0][1]
                task, job = f[b"task"].decode(), f[b"job"].decode()
                if task.startswith(tasks_prefix) and self.r.hget(keys.job_tries(job), task) and \
                        not self.r.hexists(keys.job_results(job), task):
                    return w, p["message_id"].decode(), task
            return None

        return wait_for(started, timeout, 0.005, "a worker to start a task")

    def owner(self, stream: str, entry_id: str) -> str | None:
        """The consumer an entry is pending for (None once acknowledged)."""
        p = self.r.xpending_range(stream, keys.GROUP, min=entry_id, max=entry_id, count=1)
        return p[0]["consumer"].decode() if p else None

    def assert_exact_image(self, job_id: str) -> None:
        """Every task committed once, every pixel has exactly spp samples, and the image equals
        the undisturbed render bit for bit: nothing lost, nothing counted twice."""
        j = self.job(job_id)
        assert j["state"] == "done", j.get("error")
        assert int(j["pilot_done"]) == int(j["pilot_total"]) == (SIZE // SPEC["tile_size"]) ** 2
        assert int(j["final_done"]) == int(j["final_total"]) >= 1
        results = JobStore(self.r).results(job_id)
        assert len(results) == int(j["pilot_total"]) + int(j["final_total"])
        merged = merge_results(results, SIZE * SIZE)
        assert (merged.sums.count == SPEC["spp"]).all()
        from service.assembly import image

        assert np.array_equal(image(merged.sums, SIZE, SIZE), reference())
        assert 0 < self.r.ttl(keys.job(job_id)) <= RETENTION  # the farm's retention, set by a worker


def streams_hold(r, job_id: str) -> list[str]:
    """Entries of a job still in any stream (queued or pending)."""
    out = []
    for s in keys.STREAMS:
        out += [eid.decode() for eid, f in r.xrange(s) if f.get(b"job") == job_id.encode()]
    return out


def wait_exit(proc: subprocess.Popen, timeout: float) -> tuple[int, float]:
    t0 = time.monotonic()
    code = proc.wait(timeout)
    return code, time.monotonic() - t0
