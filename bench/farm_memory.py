"""Peak and held memory of each farm process for one job: can a host serve the farm's limits?

    python bench/farm_memory.py [--size 4096] [--spp 1 | --tolerance 0.05] [--scene examples/cornell.json]

Starts a real redis-server, the API and one `tolfarm worker --concurrency 1` (bench/farm_scaling.py's
Farm), runs a warm-up job at 32^2, then the job, downloads image.exr twice (the second from the
stored merge), and prints for the worker, the API and redis-server their peak resident memory
(VmHWM) and what they still hold a second after the merge is stored, with the host's lowest MemAvailable meanwhile. A
watchdog stops the farm if the host falls below 1.5 GiB available, so the bench cannot take the
machine down with it.
"""
from __future__ import annotations

import argparse
import json
import threading
import time
from pathlib import Path

from bench.farm_scaling import Farm
from service import keys

ROOT = Path(__file__).resolve().parents[1]
LOW_GIB = 1.5  # the watchdog's floor of MemAvailable


def memory_gib(pid: int) -> dict[str, float]:
    """VmHWM (peak) and VmRSS (now) of a process, GiB."""
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmHWM", "VmRSS"):
            out[key] = int(value.split()[0]) / 2**20
    return out


def available_gib() -> float:
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemAvailable"):
            return int(line.split()[1]) / 2**20
    return float("inf")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", type=Path, default=ROOT / "examples" / "cornell.json")
    ap.add_argument("--size", type=int, default=4096, help="pixels a side")
    what = ap.add_mutually_exclusive_group()
    what.add_argument("--spp", type=int, default=None, help="a uniform job (default: 1 spp)")
    what.add_argument("--tolerance", type=float, default=None, help="an image_relmse job instead")
    args = ap.parse_args()
    doc = json.loads(args.scene.read_text())
    doc["camera"]["width"] = doc["camera"]["height"] = args.size
    body = {"scene": doc, "seed": 1}
    if args.tolerance is not None:
        body["tolerance"] = {"mode": "image_relmse", "value": args.tolerance}
    else:
        body["spp"] = args.spp or 1
    farm = Farm()
    low = {"min": available_gib(), "killed": False, "stop": False}

    def watchdog() -> None:
        while not low["stop"]:
            low["min"] = min(low["min"], available_gib())
            if low["min"] < LOW_GIB:
                low["killed"] = True
                for p in farm.workers + [farm.api, farm.redis]:
                    p.kill()
                return
            time.sleep(0.25)

    threading.Thread(target=watchdog, daemon=True).start()
    try:
        farm.set_workers(1)
        farm.run({**body, "scene": {**doc, "camera": {**doc["camera"], "width": 32, "height": 32}}})
        wall, _, fields, exr = farm.run(body)
        t0 = time.perf_counter()
        again = farm.http.get(f"/v1/jobs/{fields['id']}/image.exr")
        again.raise_for_status()
        second = time.perf_counter() - t0
        # "held after": once the first download's merge is stored (its last step, the rename, makes
        # the key), then a second for the trim; read while the store ran, it counted the merge
        stored_by = time.monotonic() + 120
        while not farm.r.exists(keys.job_image(fields["id"])) and time.monotonic() < stored_by:
            time.sleep(0.1)
        time.sleep(1.0)
        job = f"{args.size}^2, " + (f"image_relmse {args.tolerance}" if args.tolerance else f"{body['spp']} spp")
        print(f"{job}: job {wall:.1f} s (first image.exr included), second image.exr {second:.2f} s, "
              f"{len(exr) / 1e6:.0f} MB; same bytes: {again.content == exr}")
        for name, pid in (("worker", farm.workers[0].pid), ("api", farm.api.pid), ("redis", farm.redis.pid)):
            m = memory_gib(pid)
            print(f"  {name:6s} peak {m['VmHWM']:.2f} GiB, held after {m['VmRSS']:.2f} GiB")
        errors = [line for line in Path(farm.log_path[farm.api.pid]).read_text().splitlines()
                  if "Traceback" in line or '"levelname": "ERROR"' in line]
        print(f"  API log: {len(errors)} error lines")
    finally:
        low["stop"] = True
        print(f"  host MemAvailable at its lowest {low['min']:.1f} GiB"
              + ("; the watchdog stopped the farm" if low["killed"] else ""))
        farm.close()


if __name__ == "__main__":
    main()
