"""The farm's scaling and overhead, in one run against baselines measured in the same run.

    python bench/farm_scaling.py [--scene examples/cornell.json] [--size 192] [--tolerance 1e-3]
                                 [--repeats 3] [--tiny-size 128]

Starts a real redis-server, the API (`python -m service serve`) and worker processes
(`python -m service worker --concurrency 1`, one per worker), then reports medians of --repeats:

(a) scaling: the same render-to-tolerance job (image_relmse --tolerance) with 1 and with 2 worker
    processes; speed-up = wall(1) / wall(2) (target >= 1.8 on 2 cores);
(b) overhead: the same job rendered locally (renderer.local.render_to_tolerance, what `tolfarm
    render --tolerance` runs) on 2 threads in this process, against the farm with 2 workers:
    (farm wall - local wall) / farm wall (target <= 10%). Both give the same image bit for bit
    (checked);
(c) queue throughput: a uniform job of tiny tasks (1 camera sample, 4 x 4 pixels each: ~100 rays,
    well under a millisecond of rendering) through the 2 workers: pilot tasks committed per second,
    from the first task started to the last committed (job fields `started`, `pilot_finished`).

(d) timeline: every worker logs each task's start, end and CPU seconds (worker/loop.py); the last
    run of each worker count is split into pilot stage, gap, scheduling, gap, final stage (and its
    tail: from the first worker running out of final tasks to the last commit), assembly (image
    download), and each worker's idle time. The critical path from the tasks' CPU times (each stage
    list-scheduled on n workers in queue order, stages in sequence) gives the speed-up the job's
    structure allows whatever the load: predicted = makespan(1) / makespan(2).

Farm wall time = from just before POST /v1/jobs to the job's `finished` time (written by the worker
that committed its last task) plus the time to download the assembled image.exr: submission,
queueing, transfers, the scheduling stage and the merge included. Workers are warm (numba cache,
scene cache): every worker process the bench starts (it stops and starts them to change their
number) runs untimed jobs until it has rendered a pilot and a final task; so is the local renderer.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service import keys  # noqa: E402
from service.redis_conn import connect  # noqa: E402



def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of one process so far (all its threads), from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def steal_seconds() -> float:
    """CPU time the hypervisor gave other guests while this VM's vCPUs wanted it, all CPUs, so far
    (/proc/stat's steal column). On this shared VM it reaches ~16% of both cores in bursts, and a
    2-core run then loses wall time that no change here can win back."""
    return int(Path("/proc/stat").read_text().split("\n", 1)[0].split()[8]) / os.sysconf("SC_CLK_TCK")


def wait(predicate, timeout: float, what: str, interval: float = 0.05):
    deadline = time.monotonic() + timeout
    while True:
        v = predicate()
        if v:
            return v
        if time.monotonic() > deadline:
            raise SystemExit(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(interval)


class Farm:
    """redis-server, the API and a changeable number of worker processes, all children of this one."""

    def __init__(self):
        self.tmp = tempfile.mkdtemp(prefix="tolfarm-bench-")
        self.log_path: dict[int, str] = {}
        port = free_port()
        self.redis_url = f"redis://127.0.0.1:{port}/0"
        env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        self.env = env
        self.redis = subprocess.Popen(
            [shutil.which("redis-server") or "redis-server", "--port", str(port), "--bind", "127.0.0.1",
             "--save", "", "--appendonly", "no", "--dir", self.tmp], stdout=subprocess.DEVNULL)
        self.r = connect(self.redis_url)
        wait(self._ping, 10, "redis-server")
        api_port = free_port()
        self.url = f"http://127.0.0.1:{api_port}"
        self.api = self._spawn("serve", "--redis", self.redis_url, "--port", str(api_port))
        self.workers: list[subprocess.Popen] = []
        self.http = httpx.Client(base_url=self.url, timeout=60)
        wait(self._ready, 30, "the API")

    def _ping(self):
        try:
            return self.r.ping()
        except Exception:
            return False

    def _ready(self):
        try:
            return self.http.get("/readyz").status_code == 200
        except httpx.TransportError:
            return False

    def _spawn(self, *args: str) -> subprocess.Popen:
        """A farm process; its output goes to a log in the farm's temp dir (shown if a job fails)."""
        path = os.path.join(self.tmp, f"{args[0]}-{len(os.listdir(self.tmp))}.log")
        p = subprocess.Popen([sys.executable, "-m", "service", *args], env=self.env,
                             stdout=open(path, "wb"), stderr=subprocess.STDOUT)
        self.log_path[p.pid] = path
        return p

    def kinds_done(self, p: subprocess.Popen) -> set[str]:
        """Kinds of task the worker process p has committed so far (from its log)."""
        kinds = set()
        for line in Path(self.log_path[p.pid]).read_text().splitlines():
            try:
                rec = json.loads(line) if '"cpu_seconds"' in line else {}
            except ValueError:  # a line being written
                continue
            if rec.get("outcome") in ("committed", "scheduling", "scheduled", "done"):
                kinds.add(rec["kind"])
        return kinds

    def warm(self, body: dict, max_jobs: int = 8) -> int:
        """Run untimed jobs until every worker has run each kind of task (numba kernels loaded
        from the cache, the scene fetched and built: ~1 CPU s and 2-5 s of wall time in a new
        process's first pilot task, which holds the pilot barrier meanwhile; ~0.14 s in its first
        scheduling task). The workers for the 2-worker runs are started anew; without this the
        timed job paid one worker's first-call cost (measured: its first pilot task 0.94 CPU s
        and 4.7 s wall against 0.04 s and 0.2 s warm, at load 5). Which worker takes the one
        scheduling task is chance, so the loop runs the job at 32 x 32 (same kernels, ~0.5 s),
        then the job itself once (its scene into every worker's cache). Returns the jobs run."""
        cam = body["scene"]["camera"]
        small = {**body, "scene": {**body["scene"], "camera": {**cam, "width": min(32, cam["width"]),
                                                              "height": min(32, cam["height"])}},
                 "tile_size": 8}
        if "tolerance" in body:
            small["task_rays"] = 1e5  # several final tasks, so both workers take some
        for n in range(max_jobs):
            if all(set(STAGES) <= self.kinds_done(p) for p in self.workers):
                break
            self.run(small)
        else:
            n = max_jobs
        if n:
            self.run(body)
        return n + (n > 0)

    def logs(self) -> str:
        return "".join(f"--- {name}\n" + Path(self.tmp, name).read_text()[-3000:]
                       for name in sorted(os.listdir(self.tmp)) if name.endswith(".log"))

    def set_workers(self, n: int) -> None:
        while len(self.workers) > n:
            p = self.workers.pop()
            p.terminate()
            p.wait(30)
        while len(self.workers) < n:
            self.workers.append(self._spawn("worker", "--redis", self.redis_url, "--concurrency", "1"))
        self.r.delete("tf:workers")  # forget stopped workers' heartbeats
        # serving, not only heartbeating: a worker beats "starting" through its kernels' warm-up,
        # and a run begun then timed one worker's warm-up against the others' rendering
        wait(lambda: sum(w["state"] in keys.WORKER_SERVING for w in self.http.get("/v1/workers").json()["workers"]) == n,
             60, f"{n} workers", interval=0.2)

    def cpu(self) -> float:
        """CPU seconds used so far by the farm: workers, API and redis-server."""
        return sum(cpu_seconds(p.pid) for p in self.workers + [self.api, self.redis])

    def run(self, body: dict) -> tuple[float, float, dict, bytes]:
        """Submit, wait for done, download image.exr. Returns (wall seconds, farm CPU seconds, job
        fields, exr bytes)."""
        cpu0 = self.cpu()
        t0 = time.time()
        resp = self.http.post("/v1/jobs", json=body)
        if resp.status_code != 201:
            raise SystemExit(f"POST /v1/jobs: {resp.status_code} {resp.text}\n{self.logs()}")
        job_id = resp.json()["id"]
        key = f"tf:job:{job_id}"

        def finished():
            state = self.r.hget(key, "state")
            return state if state in (b"done", b"failed", b"cancelled") else None

        # Wall time comes from the job's own `finished` field: polling slowly loses no precision and
        # keeps the polling out of redis-server's CPU time.
        state = wait(finished, 1200, "the job", interval=0.1)
        if state != b"done":
            raise SystemExit(f"job {job_id} {state.decode()}: {self.r.hget(key, 'error')}\n{self.logs()}")
        fields = {k.decode(): v.decode() for k, v in self.r.hgetall(key).items() if k != b"spec"}
        t1 = time.perf_counter()
        exr = self.http.get(f"/v1/jobs/{job_id}/image.exr")
        exr.raise_for_status()
        fetch = time.perf_counter() - t1
        fields.update(id=job_id, submitted=repr(t0), fetch=repr(fetch))
        return float(fields["finished"]) - t0 + fetch, self.cpu() - cpu0, fields, exr.content

    def task_log(self, job_id: str) -> list[dict]:
        """The workers' "task <outcome>" log lines of one job (start, end, cpu_seconds, kind...)."""
        out = []
        for name in os.listdir(self.tmp):
            if not name.startswith("worker"):
                continue
            for line in Path(self.tmp, name).read_text().splitlines():
                if f'"{job_id}"' not in line:
                    continue
                try:
                    rec = json.loads(line)
                except ValueError:
                    continue
                if rec.get("job") == job_id and "cpu_seconds" in rec:
                    out.append(rec)
        return out

    def close(self) -> None:
        self.http.close()
        for p in self.workers + [self.api]:
            p.terminate()
        for p in self.workers + [self.api]:
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
        self.redis.kill()
        self.redis.wait(10)
        shutil.rmtree(self.tmp, ignore_errors=True)


def local_render(doc: dict, body: dict, threads: int):
    """renderer.local.render_to_tolerance of the same job (same settings, seed, tiles)."""
    from renderer.geometry import compile_scene
    from renderer.local import render_to_tolerance
    from renderer.scene import load_scene
    from renderer.tracer import TraceSettings
    from service.jobspec import JobSpec

    job = JobSpec.model_validate(body).job_settings()
    scene = load_scene(doc)
    compiled = compile_scene(scene)
    t0, cpu0 = time.perf_counter(), time.process_time()
    res = render_to_tolerance(compiled, job, body["seed"], TraceSettings(max_depth=scene.max_depth),
                              threads=threads)
    return time.perf_counter() - t0, time.process_time() - cpu0, res


def exr_image(data: bytes) -> np.ndarray:
    from service import images

    with tempfile.NamedTemporaryFile(suffix=".exr") as f:
        f.write(data)
        f.flush()
        return images.read_exr(Path(f.name))


def load() -> str:
    one, five, _ = os.getloadavg()
    return f"load average {one:.2f} (1 min) {five:.2f} (5 min) on {os.cpu_count()} cores"


STAGES = ("pilot", "schedule", "final")  # every job's kinds of task (the warm-up waits for each)
# the critical path's stages in order: a verification task (a job with its round) splits the
# final tasks into the first round and the top-up queued after it
PATH_STAGES = ("pilot", "schedule", "final", "verify", "topup")


def makespan(cpu: dict[str, list[float]], n: int) -> float:
    """Critical path of a job on n workers from its tasks' CPU seconds (per kind, in queue order):
    each stage's tasks taken in that order by whichever worker is free first, the stages one after
    another (the barriers). Per-task queue overhead and other load are left out."""
    total = 0.0
    for kind in PATH_STAGES:
        free = [0.0] * n
        for c in cpu.get(kind, []):
            i = free.index(min(free))
            free[i] += c
        total += max(free)
    return total


def task_cpu(tasks: list[dict], by_number: bool = False) -> dict[str, list[float]]:
    """CPU seconds of each committed task per kind, in the order the tasks were taken (queue
    order: the workers take the oldest entry first), or by task number (f0, f1, ...: the order
    final tasks were queued in before they were queued longest predicted first)."""
    out: dict[str, list[float]] = {}
    key = (lambda t: (t["task"][0], int(t["task"][1:] or 0))) if by_number else (lambda t: t["start"])
    verified = max((t["end"] for t in tasks if t["kind"] == "verify"), default=float("inf"))
    for t in sorted(tasks, key=key):
        if t["outcome"] in ("committed", "scheduling", "scheduled", "pilot-round", "done", "verified"):
            kind = "topup" if t["kind"] == "final" and t["start"] >= verified else t["kind"]
            out.setdefault(kind, []).append(t["cpu_seconds"])
    return out


def timeline(fields: dict, tasks: list[dict]) -> list[tuple[str, float, str]]:
    """Where one job's wall time went: rows (what, seconds, note), from submission to the image."""
    t0, fin, fetch = float(fields["submitted"]), float(fields["finished"]), float(fields["fetch"])
    by = {k: [t for t in tasks if t["kind"] == k] for k in STAGES}
    if not all(by.values()):
        return [("(no task log lines for this job)", float("nan"), "")]
    span = {k: (min(t["start"] for t in v), max(t["end"] for t in v)) for k, v in by.items()}
    workers = sorted({t["worker"] for t in tasks})
    last_final = [max((t["end"] for t in by["final"] if t["worker"] == w), default=span["final"][0])
                  for w in workers]
    wall = fin - t0 + fetch
    rows = [
        ("submit -> first pilot task", span["pilot"][0] - t0, ""),
        ("pilot stage", span["pilot"][1] - span["pilot"][0], f"{len(by['pilot'])} tasks"),
        ("gap before scheduling", span["schedule"][0] - span["pilot"][1], ""),
        ("scheduling task", span["schedule"][1] - span["schedule"][0],
         f"{sum(t['cpu_seconds'] for t in by['schedule']):.2f} CPU s"),
        ("gap before final", span["final"][0] - span["schedule"][1], ""),
        ("final stage", span["final"][1] - span["final"][0],
         f"{len(by['final'])} tasks; tail (first worker out of work -> last commit) "
         f"{span['final'][1] - min(last_final):.2f} s"),
        *_verification_rows(tasks, span["final"]),
        ("last commit -> finished + image download (assembly)", fin - span["final"][1] + fetch, ""),
        ("wall", wall, ""),
    ]
    for w in workers:
        busy = sum(t["end"] - t["start"] for t in tasks if t["worker"] == w)
        cpu = sum(t["cpu_seconds"] for t in tasks if t["worker"] == w)
        rows.append((f"worker {w.split(':')[1]} idle", wall - busy,
                     f"busy {busy:.2f} s, {cpu:.2f} CPU s in {sum(t['worker'] == w for t in tasks)} tasks"))
    return rows


def _verification_rows(tasks: list[dict], final: tuple[float, float]) -> list[tuple[str, float, str]]:
    """The final stage split at its verification task(s): first round, verification, top-up."""
    ver = [t for t in tasks if t["kind"] == "verify"]
    if not ver:
        return []
    v0, v1 = min(t["start"] for t in ver), max(t["end"] for t in ver)
    topup = sum(t["kind"] == "final" and t["start"] >= v1 for t in tasks)
    return [("  of it: first round, to the verification task", v0 - final[0], ""),
            ("  of it: verification task", v1 - v0, f"{sum(t['cpu_seconds'] for t in ver):.2f} CPU s"),
            ("  of it: top-up, after it", final[1] - v1, f"{topup} tasks")]


def print_timeline(n: int, fields: dict, tasks: list[dict]) -> None:
    print(f"    timeline of the last job with {n} worker(s):")
    for what, sec, note in timeline(fields, tasks):
        print(f"      {what:<52} {sec:7.2f} s  {note}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="examples/cornell.json")
    # A job of ~14 CPU s (192^2 at relMSE 2.5e-4): the job this bench was written for (~22 CPU s
    # at relMSE 1e-3 in session 4) shrank to ~4.8 CPU s as the method got faster, and its fixed
    # serial part (two pilot rounds' scheduling tasks, the verification task, submission and
    # download: ~0.4-0.5 s, measured session 14) then weighed 25-30% of the 2-worker wall time;
    # `--tolerance 1e-3` still measures that job.
    ap.add_argument("--size", type=int, default=192, help="image width = height, pixels")
    ap.add_argument("--tolerance", type=float, default=2.5e-4, help="image_relmse tolerance")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--task-rays", type=float, default=1e6, help="predicted rays per final task: "
                    "small enough that 2 workers share the last tasks evenly (the local render cuts "
                    "the same tasks)")
    ap.add_argument("--tile", type=int, default=None, help="pilot tile edge, pixels (the job's tile_size; default the API's)")
    ap.add_argument("--tiny-size", type=int, default=128, help="image edge of the tiny-task job")
    ap.add_argument("--no-verify", action="store_true",
                    help="the job without its verification round (renderer.verify), farm and local")
    args = ap.parse_args()

    doc = json.loads((ROOT / args.scene).read_text())
    doc["camera"]["width"] = doc["camera"]["height"] = args.size
    err = f"image_relmse tolerance {args.tolerance:g}"
    body = {"scene": doc, "tolerance": {"mode": "image_relmse", "value": args.tolerance,
                                        "verify": not args.no_verify}, "seed": 3, "task_rays": args.task_rays}
    if args.tile:
        body["tile_size"] = args.tile
    print(f"job: {args.scene} at {args.size}x{args.size}, {err}, seed 3, {args.task_rays:g} predicted "
          f"rays per final task; {load()}", flush=True)

    local_render(doc, body, 2)  # warm-up (numba cache, Embree)
    farm = Farm()
    try:
        walls: dict[str, list[float]] = {"local": [], "farm1": [], "farm2": []}
        cpus: dict[str, list[float]] = {"local": [], "farm1": [], "farm2": []}
        steals: dict[str, list[float]] = {"local": [], "farm1": [], "farm2": []}
        info, logs = {}, {}
        for rep in range(args.repeats):
            for n in (2, 1) if rep % 2 == 0 else (1, 2):  # alternate, so drifting load hits both
                farm.set_workers(n)
                warmed = farm.warm(body)  # untimed: scene cache, first numba calls in new workers
                st0 = steal_seconds()
                wall, cpu, fields, exr = farm.run(body)
                steals[f"farm{n}"].append((steal_seconds() - st0) / wall / 2)  # share of 2 cores
                walls[f"farm{n}"].append(wall)
                cpus[f"farm{n}"].append(cpu)
                info[n] = fields
                logs[n] = farm.task_log(fields["id"])
                print(f"  run {rep + 1}: farm, {n} worker(s): {wall:.2f} s, {cpu:.2f} CPU s "
                      f"({fields['final_total']} final tasks, predicted error "
                      f"{float(fields['predicted_error']):.4g}; after {warmed} untimed warm-up "
                      f"job(s); steal {100 * steals[f'farm{n}'][-1]:.1f}% of the cores)", flush=True)
            st0 = steal_seconds()
            wall, cpu, res = local_render(doc, body, 2)
            steals["local"].append((steal_seconds() - st0) / wall / 2)
            walls["local"].append(wall)
            cpus["local"].append(cpu)
            print(f"  run {rep + 1}: local, 2 threads: {wall:.2f} s, {cpu:.2f} CPU s; steal "
                  f"{100 * steals['local'][-1]:.1f}%", flush=True)
            same = np.array_equal(exr_image(exr), res.out.image.astype(np.float32))
            if not same:
                raise SystemExit("the farm's image differs from the local render's")
        med = {k: statistics.median(v) for k, v in walls.items()}
        speedup = med["farm1"] / med["farm2"]
        overhead = (med["farm2"] - med["local"]) / med["farm2"]
        rays = int(info[2]["pilot_rays"]) + int(info[2]["final_rays"])
        print(f"\n(a) speed-up 1 -> 2 workers at {err}: {med['farm1']:.2f} s / {med['farm2']:.2f} s = "
              f"{speedup:.2f}x (target >= 1.8x); {rays / 1e6:.1f} M rays per job, images identical")
        pairs = [a / b for a, b in zip(walls["farm1"], walls["farm2"])]
        calm = [a / b for a, b, s1, s2 in zip(walls["farm1"], walls["farm2"], steals["farm1"], steals["farm2"])
                if max(s1, s2) < 0.03]
        # wall time the runs would have taken with the cores the host withheld given back
        fair = [a * (1 - s1) / (b * (1 - s2)) for a, b, s1, s2
                in zip(walls["farm1"], walls["farm2"], steals["farm1"], steals["farm2"])]
        print(f"    per repeat (1- and 2-worker runs back to back): {', '.join(f'{x:.2f}' for x in pairs)}x; "
              f"over the repeats whose runs lost < 3% of the cores to steal: "
              + (f"median {statistics.median(calm):.2f}x of {len(calm)}" if calm else "none")
              + f"; steal-corrected (wall x (1 - steal share)): {', '.join(f'{x:.2f}' for x in fair)}x, "
              f"median {statistics.median(fair):.2f}x")
        cpu = {k: statistics.median(v) for k, v in cpus.items()}
        print(f"    CPU seconds per job (robust to other load): 1 worker {cpu['farm1']:.2f}, 2 workers "
              f"{cpu['farm2']:.2f}, local {cpu['local']:.2f}")
        print(f"(b) farm overhead at {err}: farm (2 workers) {med['farm2']:.2f} s vs local "
              f"(2 threads) {med['local']:.2f} s: {100 * overhead:.1f}% of the farm's wall time "
              f"(target <= 10%); in CPU time: (farm - local) / farm = "
              f"{100 * (cpu['farm2'] - cpu['local']) / cpu['farm2']:.1f}%", flush=True)
        print("(d) where the wall time goes (worker task logs)")
        for n in (1, 2):
            print_timeline(n, info[n], logs[n])
        for n in (1, 2):
            c = task_cpu(logs[n])
            m1, m2 = makespan(c, 1), makespan(c, 2)
            print(f"    critical path from the task CPU times of the {n}-worker job: "
                  f"{m1:.2f} s on 1 worker, {m2:.2f} s on 2: predicted speed-up {m1 / m2:.2f}x "
                  f"(in task-number order: {m1 / makespan(task_cpu(logs[n], True), 2):.2f}x; "
                  f"scheduling {sum(c.get('schedule', [])):.2f} CPU s, final tasks "
                  f"{min(c.get('final', [0])):.2f}-{max(c.get('final', [0])):.2f} CPU s)", flush=True)

        tps = []
        tiny = {"scene": {**doc, "camera": {**doc["camera"], "width": args.tiny_size,
                                            "height": args.tiny_size}},
                "spp": 1, "pilot": {"spp": 1}, "tile_size": 4, "seed": 1}
        farm.set_workers(2)
        if farm.warm(tiny) == 0:
            farm.run(tiny)  # warm-up: the tiny job's scene
        for _ in range(args.repeats):
            _, _, fields, _ = farm.run(tiny)
            n = int(fields["pilot_total"])
            tps.append(n / (float(fields["pilot_finished"]) - float(fields["started"])))
        print(f"(c) queue throughput, 2 workers: {statistics.median(tps):.0f} tasks/s (median of "
              f"{', '.join(f'{t:.0f}' for t in tps)}) over {n} tiny tasks per job (4x4 pixels, "
              f"1 spp each: take, start, fetch spec, render ~100 rays, commit, heartbeat)")
        print(f"{load()}")
    finally:
        farm.close()


if __name__ == "__main__":
    main()
