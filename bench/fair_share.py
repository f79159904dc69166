"""Fair share within a priority: how long a small job waits behind a big one of the same priority.

    python bench/fair_share.py [--workers 2] [--big-size 128] [--big-spp 64] [--tile 8] [--repeats 3]

Starts a real farm (bench/farm_scaling.Farm: redis-server, the API, worker processes), submits a
big uniform job (the Cornell box, --big-size^2 at --big-spp in --tile^2 tiles: hundreds of tasks),
waits until its first task is committed, then submits a small one (32^2, 4 spp, one task) at the
same priority. Reports, medians of --repeats:
- the small job's latency (submission to its `finished` field);
- the big job's remaining time after the small job's submission: a lower bound on what the small
  job waited when the queue was first come, first served (its one task came after every queued
  task of the big job; README's earlier measurement: 17 s behind a 3431-task job);
- the big job's wall time, against the same job run alone (what fair share costs it).
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.farm_scaling import Farm, wait  # noqa: E402


def body(scene: dict, size: int, spp: int, tile: int) -> dict:
    cam = {**scene["camera"], "width": size, "height": size}
    return {"scene": {**scene, "camera": cam}, "spp": spp, "tile_size": tile, "seed": 1}


def field(farm: Farm, job_id: str, name: str) -> str | None:
    v = farm.r.hget(f"tf:job:{job_id}", name)
    return v.decode() if v is not None else None


def submit(farm: Farm, b: dict) -> tuple[str, float]:
    t = time.time()
    resp = farm.http.post("/v1/jobs", json=b)
    if resp.status_code != 201:
        raise SystemExit(f"POST /v1/jobs: {resp.status_code} {resp.text}")
    return resp.json()["id"], t


def wait_done(farm: Farm, job_id: str) -> float:
    """The job's `finished` time (unix seconds)."""
    state = wait(lambda: (s := field(farm, job_id, "state")) in ("done", "failed", "cancelled") and s, 1200,
                 "a job", interval=0.05)
    if state != "done":
        raise SystemExit(f"job {job_id} {state}: {field(farm, job_id, 'error')}\n{farm.logs()}")
    return float(field(farm, job_id, "finished"))


def one_round(farm: Farm, big: dict, small: dict) -> dict:
    big_id, t_big = submit(farm, big)
    wait(lambda: int(field(farm, big_id, "pilot_done") or 0) > 0, 120, "the big job's first task", interval=0.02)
    small_id, t_small = submit(farm, small)
    end_small = wait_done(farm, small_id)
    end_big = wait_done(farm, big_id)
    return {"small_latency": end_small - t_small, "big_remaining": end_big - t_small,
            "big_wall": end_big - t_big, "big_tasks": int(field(farm, big_id, "pilot_total"))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", type=Path, default=ROOT / "examples" / "cornell.json")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--big-size", type=int, default=128)
    ap.add_argument("--big-spp", type=int, default=64)
    ap.add_argument("--tile", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    scene = json.loads(args.scene.read_text())
    big, small = body(scene, args.big_size, args.big_spp, args.tile), body(scene, 32, 4, 32)
    farm = Farm()
    try:
        farm.set_workers(args.workers)
        farm.warm(small)
        farm.run(body(scene, args.big_size, 1, args.tile))  # the big job's scene into every worker
        alone = [farm.run(big)[0] for _ in range(args.repeats)]
        rounds = [one_round(farm, big, small) for _ in range(args.repeats)]
    finally:
        farm.close()
    med = {k: statistics.median(r[k] for r in rounds) for k in rounds[0]}
    print(f"{args.workers} workers; big job {args.big_size}^2 at {args.big_spp} spp in {args.tile}^2 tiles "
          f"({med['big_tasks']} tasks), small job 32^2 at 4 spp (1 task); medians of {args.repeats}")
    runs = ", ".join(f"{r['small_latency']:.2f}" for r in rounds)
    print(f"small job's latency: {med['small_latency']:.2f} s (runs: {runs})")
    print(f"big job's remaining time at the small job's submission (first come, first served would "
          f"have the small job wait at least this): {med['big_remaining']:.2f} s")
    runs = ", ".join(f"{x:.2f}" for x in alone)
    print(f"big job's wall time: {med['big_wall']:.2f} s with the small job, {statistics.median(alone):.2f} s "
          f"alone (runs alone: {runs})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
