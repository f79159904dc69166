"""Load on one API process, on loopback: N jobs submitted at once, then status polls at a fixed rate.

    python bench/load.py [--jobs 50] [--seconds 30] [--rate 200] [--workers 1] [--out bench/out/load.json]

Starts a whole farm with `tolfarm up` (redis-server, one uvicorn API process, worker processes) on a
free port, submits `--jobs` small uniform jobs concurrently, then for `--seconds` issues GET
/v1/jobs/{id} at `--rate` per second, open loop (each poll is sent at its scheduled time whether or
not earlier ones have answered, so a slow API shows up as latency, not as a lower rate). Reports the
status call's latency percentiles, the achieved rate, every error (any non-2xx or transport error),
and whether every job completed. The client runs on the same 2 cores as the farm, so the latencies
include its own scheduling; the target is p99 < 50 ms.

`run_load` is also the body of tests/service/test_load.py (shorter, no latency assertion).
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def small_job(width: int = 16, spp: int = 4) -> dict:
    """The example Cornell box at width x width pixels, uniform spp, one pilot tile."""
    scene = json.loads((ROOT / "examples" / "cornell.json").read_text())
    scene["camera"]["width"] = scene["camera"]["height"] = width
    return {"scene": scene, "spp": spp, "pilot": {"spp": 2}, "tile_size": width}


@dataclass
class LoadResult:
    jobs: int
    seconds: float
    rate_target: float
    polls: int = 0
    rate_achieved: float = 0.0
    errors: list[str] = field(default_factory=list)
    submit_ms: dict[str, float] = field(default_factory=dict)
    status_ms: dict[str, float] = field(default_factory=dict)  # from sending the request
    status_from_schedule_ms: dict[str, float] = field(default_factory=dict)  # + waiting for a connection
    jobs_done: int = 0
    states: dict[str, int] = field(default_factory=dict)
    drain_seconds: float = 0.0


def percentiles(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms, dtype=np.float64)
    return {"p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max())} if a.size else {}


async def run_load(url: str, body: dict, jobs: int, seconds: float, rate: float,
                   token: str | None = None, drain_timeout: float = 300.0) -> LoadResult:
    """Submit `jobs` copies of `body` at once, poll their status at `rate`/s for `seconds`, then
    wait (<= drain_timeout s) until every job is finished."""
    res = LoadResult(jobs=jobs, seconds=seconds, rate_target=rate)
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    # keep-alive expiry below uvicorn's 5 s keep-alive timeout: the submit connections sit idle
    # through the polling phase, and reusing one the server is closing at that moment fails
    # the request (RemoteProtocolError or ReadError) with no fault of the API's
    limits = httpx.Limits(max_connections=256, max_keepalive_connections=256, keepalive_expiry=2.0)
    async with httpx.AsyncClient(base_url=url, headers=headers, timeout=30, limits=limits) as c:

        async def timed(method: str, path: str, **kw) -> tuple[httpx.Response | None, float]:
            t0 = time.perf_counter()
            try:
                resp = await c.request(method, path, **kw)
            except httpx.HTTPError as exc:
                res.errors.append(f"{method} {path}: {type(exc).__name__}: {exc}")
                return None, (time.perf_counter() - t0) * 1e3
            ms = (time.perf_counter() - t0) * 1e3
            if resp.status_code >= 300:
                res.errors.append(f"{method} {path}: {resp.status_code} {resp.text[:200]}")
            return resp, ms

        submitted = await asyncio.gather(*(timed("POST", "/v1/jobs", json=body) for _ in range(jobs)))
        res.submit_ms = percentiles([ms for _, ms in submitted])
        ids = [r.json()["id"] for r, _ in submitted if r is not None and r.status_code == 201]
        if not ids:
            return res

        host, port = c.base_url.host, c.base_url.port
        sent_ms, sched_ms = await poll_open_loop(host, port, ids, seconds, rate, headers, res)
        res.polls = len(sent_ms) + sum(e.startswith("GET ") for e in res.errors)
        res.status_ms = percentiles(sent_ms)
        res.status_from_schedule_ms = percentiles(sched_ms)

        t0, states = time.perf_counter(), {}
        while time.perf_counter() - t0 < drain_timeout:
            states = {}
            for i in ids:
                resp, _ = await timed("GET", f"/v1/jobs/{i}")
                state = resp.json()["state"] if resp is not None and resp.status_code == 200 else "?"
                states[state] = states.get(state, 0) + 1
            if set(states) <= {"done", "failed", "cancelled"}:
                break
            await asyncio.sleep(0.5)
        res.drain_seconds = time.perf_counter() - t0
        res.states, res.jobs_done = states, states.get("done", 0)
    return res


async def poll_open_loop(host: str, port: int, ids: list[str], seconds: float, rate: float,
                         headers: dict[str, str], res: LoadResult,
                         connections: int = 32) -> tuple[list[float], list[float]]:
    """GET /v1/jobs/{id} at `rate`/s for `seconds`, round robin over `ids`, on `connections`
    keep-alive HTTP/1.1 connections of a minimal client (httpx's own per-request CPU would make
    the client, not the API, the bottleneck on 2 cores). Returns the latencies in ms from sending
    each request, and from its scheduled time (which adds any wait for a free connection)."""
    queue: asyncio.Queue = asyncio.Queue()
    sent_ms: list[float] = []
    sched_ms: list[float] = []
    extra = "".join(f"{k}: {v}\r\n" for k, v in headers.items())

    async def connection():
        reader = writer = None
        while True:
            item = await queue.get()
            if item is None:
                break
            i, t_sched = item
            path = f"/v1/jobs/{ids[i % len(ids)]}"
            try:
                if writer is None:
                    reader, writer = await asyncio.open_connection(host, port)
                t0 = time.perf_counter()
                writer.write(f"GET {path} HTTP/1.1\r\nHost: {host}\r\n{extra}\r\n".encode())
                status = int((await reader.readline()).split()[1])
                length = 0
                while (line := await reader.readline()) not in (b"\r\n", b""):
                    name, _, value = line.partition(b":")
                    if name.strip().lower() == b"content-length":
                        length = int(value)
                body = await reader.readexactly(length)
                t1 = time.perf_counter()
            except (OSError, ValueError, IndexError, asyncio.IncompleteReadError) as exc:
                res.errors.append(f"GET {path}: {type(exc).__name__}: {exc}")
                writer = None
                continue
            if status != 200 or b'"state"' not in body:
                res.errors.append(f"GET {path}: {status} {body[:200]!r}")
                continue
            sent_ms.append((t1 - t0) * 1e3)
            sched_ms.append((t1 - t_sched) * 1e3)
        if writer is not None:
            writer.close()

    pool = [asyncio.create_task(connection()) for _ in range(connections)]
    n, start = int(seconds * rate), time.perf_counter()
    for i in range(n):
        t_sched = start + i / rate
        delay = t_sched - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        queue.put_nowait((i, t_sched))
    for _ in pool:
        queue.put_nowait(None)
    await asyncio.gather(*pool)
    res.rate_achieved = n / (time.perf_counter() - start)
    return sent_ms, sched_ms


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=50)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--rate", type=float, default=200.0, help="status polls per second")
    ap.add_argument("--workers", type=int, default=1, help="worker processes")
    ap.add_argument("--out", default=str(ROOT / "bench" / "out" / "load.json"))
    args = ap.parse_args()

    # SIGTERM (e.g. `timeout`) unwinds like Ctrl-C, so the farm below is stopped, never orphaned.
    signal.signal(signal.SIGTERM, lambda *_: os.kill(os.getpid(), signal.SIGINT))
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    env.pop("TOLFARM_API_TOKENS", None)
    farm = subprocess.Popen([sys.executable, "-m", "service", "up", "--port", str(port),
                             "--workers", str(args.workers)], env=env)
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(url + "/readyz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if farm.poll() is not None or time.monotonic() > deadline:
                print("the farm did not start", file=sys.stderr)
                return 1
            time.sleep(0.2)
        res = asyncio.run(run_load(url, small_job(), args.jobs, args.seconds, args.rate))
    finally:
        farm.send_signal(signal.SIGINT)  # `tolfarm up` stops its API, workers and Redis on Ctrl-C
        try:
            farm.wait(30)
        except subprocess.TimeoutExpired:
            farm.kill()
    out = asdict(res) | {"workers": args.workers, "cpu_count": os.cpu_count(),
                         "errors": res.errors[:20], "error_count": len(res.errors)}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    s = res.status_ms
    print(f"{res.jobs} jobs submitted at once (submit p99 {res.submit_ms.get('p99', 0):.1f} ms); "
          f"{res.polls} status polls in {res.seconds:.0f} s ({res.rate_achieved:.1f}/s of {res.rate_target:.0f}/s): "
          f"p50 {s.get('p50', 0):.1f} ms, p90 {s.get('p90', 0):.1f} ms, p99 {s.get('p99', 0):.1f} ms, "
          f"max {s.get('max', 0):.1f} ms (p99 from the scheduled time "
          f"{res.status_from_schedule_ms.get('p99', 0):.1f} ms); errors {len(res.errors)}; jobs done {res.jobs_done}/{res.jobs} "
          f"({res.drain_seconds:.1f} s after the polls); written to {args.out}")
    return 0 if not res.errors and res.jobs_done == res.jobs else 1


if __name__ == "__main__":
    sys.exit(main())
