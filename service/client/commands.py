"""`tolfarm submit | jobs | status | cancel | fetch | workers`: use a farm through its REST API.

    tolfarm submit SCENE --tolerance 0.02 [--mode M] [--wait [-o DIR]]    submit; follow; download
    tolfarm submit SCENE --spp 64 --wait                                  uniform sampling
    tolfarm jobs [--state S]          tolfarm status ID [--json]
    tolfarm cancel ID                 tolfarm fetch ID [-o DIR]
    tolfarm workers [--json]          the workers' last heartbeats

SCENE: a tolfarm scene (JSON), a Mitsuba 3 XML file or a Mitsuba 3 dict as JSON; the mesh files it
names are read from beside it and uploaded with it. --server / --token, or TOLFARM_SERVER /
TOLFARM_TOKEN (service/client/settings.py).
"""
from __future__ import annotations

import argparse
import json
import math
import re
import time
from pathlib import Path

from pydantic import ValidationError

from service import keys
from service.cli import CliError, clear_rate_maps, duration, make_folder, path_argument, pydantic_message, warn
from service.client.scene_files import add_scene_arguments, read_scene_file

MODES = ("pixel_absolute", "pixel_relative", "image_relmse")
FINISHED = ("done", "failed", "cancelled")
MAX_RATE_MAPS = 16  # the API's pilot rates hold at most 16 levels
MAX_INTERVAL_S = 3600  # submit --wait's seconds between polls
# what the commands read of the API's answers (service.routers.jobs' JobStatus, JobCreated, JobPage)
STATUS = ("id", "state", "stage", "progress", "spec", "width", "height", "elapsed", "priority")


def register(sub) -> None:
    conn = argparse.ArgumentParser(add_help=False)
    conn.add_argument("--server", help="the farm's API URL (default $TOLFARM_SERVER or http://127.0.0.1:8000)")
    conn.add_argument("--token", help="API token (default $TOLFARM_TOKEN)")

    p = sub.add_parser("submit", parents=[conn], help="submit a scene to a farm")
    p.add_argument("scene", type=path_argument, help="scene file: tolfarm JSON, Mitsuba XML or Mitsuba dict JSON")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--tolerance", type=float, help="render to this error (see --mode)")
    what.add_argument("--spp", type=int, help="uniform sampling, camera samples per pixel")
    p.add_argument("--mode", choices=MODES, default=None, help="tolerance mode (default pixel_relative)")
    add_scene_arguments(p)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--priority", type=int, default=None,
                   help=f"{keys.PRIORITY_MIN}-{keys.PRIORITY_MAX}, higher is taken first (default {keys.PRIORITY_DEFAULT})")
    p.add_argument("--wait", action="store_true", help="follow the job with a progress bar, then download its outputs")
    p.add_argument("-o", "--out", type=path_argument, help="with --wait: folder for the outputs (default ./<job id>)")
    p.add_argument("--interval", type=float, default=0.5, help="seconds between status polls")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_submit)

    p = sub.add_parser("jobs", parents=[conn], help="list a farm's jobs")
    p.add_argument("--state", choices=("queued", "pilot", "scheduling", "final") + FINISHED)
    p.add_argument("--limit", type=int, default=50)
    p.set_defaults(func=cmd_jobs)

    p = sub.add_parser("status", parents=[conn], help="show one job")
    p.add_argument("id")
    p.add_argument("--json", action="store_true", help="print the API's JSON")
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("cancel", parents=[conn], help="cancel a job")
    p.add_argument("id")
    p.set_defaults(func=cmd_cancel)

    p = sub.add_parser("fetch", parents=[conn], help="download a finished job's outputs")
    p.add_argument("id")
    p.add_argument("-o", "--out", type=path_argument, help="folder (default ./<job id>)")
    p.set_defaults(func=cmd_fetch)


    p = sub.add_parser("workers", parents=[conn], help="list a farm's workers and their state")
    p.add_argument("--json", action="store_true", help="print the API's JSON")
    p.set_defaults(func=cmd_workers)


def client(args):
    """A FarmClient from --server/--token or the environment (httpx imported only when needed, so
    `tolfarm serve` and `tolfarm worker` do not pay for it)."""
    from service.client.api import FarmClient
    from service.client.settings import ClientSettings

    from service.settings import PREFIX

    given = {k: v for k in ("server", "token") if (v := getattr(args, k)) is not None}
    try:
        settings = ClientSettings(**given)
    except ValidationError as exc:
        # named as the user gave it, the flag or the variable ('server: ...' said neither), with
        # the value of a variable whose message lacks it (TOLFARM_TIMEOUT=0), never the token
        e = exc.errors()[0]
        field = str(e["loc"][0]) if e["loc"] else "settings"
        where = f"--{field}" if field in given else f"{PREFIX}{field.upper()}"
        if field not in given and field not in ("server", "token"):
            where += f"={e['input']}"
        raise CliError(f"{where}: {pydantic_message(e)}") from None
    return FarmClient(settings)


def job_path(job_id: str) -> str:
    # service.keys.JOB_ID (the farm's ids are 32 hex digits): "?" or "#" made another URL (a
    # 307 said "is ... a tolfarm API?"), "." the job list (a KeyError) and a newline an InvalidURL,
    # tracebacks both (a bad-input sweep, session 33)
    if not re.fullmatch(keys.JOB_ID, job_id):
        raise CliError(f"{job_id!r} is not a job id")
    return f"/v1/jobs/{job_id}"


# -- submit and follow -----------------------------------------------------------------------------


def cmd_submit(args) -> int:
    if args.spp is not None and args.spp < 1:
        raise CliError(f"--spp must be >= 1, got {args.spp}")
    if args.tolerance is not None and not (math.isfinite(args.tolerance) and args.tolerance > 0):
        raise CliError(f"--tolerance must be a finite number > 0, got {args.tolerance}")
    if args.mode is not None and args.spp is not None:  # was ignored, silently (session 33)
        raise CliError("--mode is for --tolerance jobs")
    if args.seed is not None and not 0 <= args.seed < 2**63:
        raise CliError(f"--seed must be in [0, 2^63), got {args.seed}")
    if args.priority is not None and not keys.PRIORITY_MIN <= args.priority <= keys.PRIORITY_MAX:
        # before the scene is read and uploaded: the API's 422 named its field, 'body.priority'
        raise CliError(f"--priority must be in [{keys.PRIORITY_MIN}, {keys.PRIORITY_MAX}], got {args.priority}")
    # at most MAX_INTERVAL_S: 1e308 passed, the job was submitted, and the first sleep between polls
    # was an OverflowError traceback (a bad-input sweep, session 35)
    if not (math.isfinite(args.interval) and 0 < args.interval <= MAX_INTERVAL_S):
        raise CliError(f"--interval must be a number of seconds > 0 and at most {MAX_INTERVAL_S}, got {args.interval:g}")
    if args.out is not None and not args.wait:
        raise CliError("-o is for --wait (or use tolfarm fetch ID -o DIR later)")
    if args.wait:
        make_folder(args.out or Path("."))  # a folder the outputs cannot go to is refused before the job runs
    scene = read_scene_file(args.scene, args.format, args.defines)  # refused here, before any upload
    for w in scene.imported.warnings:
        warn(w)
    body = scene.upload()
    if args.tolerance is not None:
        body["tolerance"] = {"mode": args.mode or "pixel_relative", "value": args.tolerance}
    else:
        body["spp"] = args.spp
    if args.seed is not None:
        body["seed"] = args.seed
    if args.priority is not None:
        body["priority"] = args.priority
    with client(args) as c:
        created = c.json("POST", "/v1/jobs", fields=("id", "urls"), json=body)
        job_id = created["id"]
        print(f"job {job_id} submitted ({c.server}{created['urls']['self']})", flush=True)
        if not args.wait:
            return 0
        st = follow(c, job_id, args.interval, not args.no_progress)
        return finish(c, st, args.out)


def follow(c, job_id: str, interval: float, show: bool) -> dict:
    """Poll the job until it finishes, with one progress bar per stage (pilot tasks, scheduling,
    final tasks); the bar shows rays, the predicted error and the ETA. Returns the last status.
    A server unreachable or answering 503 meanwhile is retried (FarmClient.poll), for a while."""
    from tqdm import tqdm

    bar = tqdm(total=None, unit="task", disable=not show, dynamic_ncols=True)
    stage = None
    try:
        while True:
            st = c.poll(job_path(job_id), fields=STATUS)  # an API or Redis restart is waited out, not fatal
            state = st["state"]
            now = "pilot" if state in ("queued", "pilot") else "final" if state in ("final", "done") else state
            prog = st["progress"].get(now if now in ("pilot", "final") else last_stage(st))
            if now != stage:
                stage = now
                bar.reset()
                bar.total = prog["tasks_total"] if prog else None
                bar.set_description(now)
            if prog is not None:
                if prog["tasks_total"] is not None and bar.total != prog["tasks_total"]:
                    bar.total = prog["tasks_total"]
                bar.n = prog["tasks_done"]
                bar.set_postfix_str(postfix(st, prog), refresh=False)
            bar.refresh()
            if state in FINISHED:
                return st
            time.sleep(interval)
    finally:
        bar.close()


def last_stage(st: dict) -> str:
    """The stage whose progress the bar shows for a job scheduling, failed or cancelled: the one it
    is (or ended) in, or its pilot in the scheduling step. Such a bar had kept the poll before,
    stale ('failed: 0task, queued, 0.00 Mrays' for a job whose pilot had done 18k rays)."""
    return "final" if st["stage"] == "final" else "pilot"


def postfix(st: dict, prog: dict) -> str:
    parts = ["queued"] if st["state"] == "queued" else []
    parts.append(f"{prog['rays_done'] / 1e6:.2f}" + (f"/{prog['rays_predicted'] / 1e6:.2f}" if prog.get(
        "rays_predicted") else "") + " Mrays")
    if st.get("predicted_error") is not None:
        parts.append(f"predicted {st['spec'].get('tolerance', {}).get('mode', 'error')} {st['predicted_error']:.3g}")
    if st.get("eta") is not None:
        parts.append(f"ETA {st['eta']:.0f} s")
    return ", ".join(parts)


def finish(c, st: dict, out: Path | None) -> int:
    if st["state"] != "done":
        raise CliError(f"job {st['id']} {st['state']} in stage {st['stage']}"
                       + (f": {st['error']}" if st.get("error") else ""))
    out = out or Path(st["id"])
    written = download(c, st, out)
    print(f"job {st['id']} done in {duration(st['elapsed'])}: {len(written)} files in {out}")
    return 0


# -- outputs ---------------------------------------------------------------------------------------


def download(c, st: dict, out: Path) -> list[Path]:
    """Write a finished job's outputs into `out`: image.exr/.png, summary.json, error.exr and the
    maps (samples, rays, and for tolerance jobs the rate maps r1, r2, ...)."""
    base = job_path(st["id"])
    make_folder(out / "maps")
    clear_rate_maps(out / "maps")
    names = ["image.exr", "image.png", "summary.json", "error.exr", "maps/samples.png", "maps/rays.png"]
    names += [f"maps/r{i}.png" for i in range(1, MAX_RATE_MAPS + 1)] if st["spec"].get("tolerance") else []
    written = []
    for name in names:
        resp = c.request("GET", f"{base}/{name}", ok=(404, 409))
        if resp.status_code >= 400:
            if name.startswith("maps/r"):
                break  # past the plan's last level
            continue  # e.g. no error map for this job
        path = out / name
        try:
            path.write_bytes(resp.content)
        except OSError as exc:
            raise CliError(f"cannot write {path}: {exc.strerror or exc}") from None
        written.append(path)
    return written



def cmd_fetch(args) -> int:
    with client(args) as c:
        st = c.json("GET", job_path(args.id), fields=STATUS)
        if st["state"] != "done":
            if st["state"] in FINISHED:
                return finish(c, st, args.out)
            # the state of a job being rendered is its stage's name ('is still final' read as nonsense)
            doing = "queued" if st["state"] == "queued" else f"rendering (stage: {st['stage']})"
            raise CliError(f"job {args.id} is still {doing}; try again when it is done "
                           f"(tolfarm status {args.id} shows its progress, tolfarm submit --wait follows a job)")
        return finish(c, st, args.out)


# -- inspect ---------------------------------------------------------------------------------------


def progress_text(st: dict) -> str:
    state = st["state"]
    if state in ("queued", "pilot", "final"):
        stage = "final" if state == "final" else "pilot"
        p = st["progress"][stage]
        return f"{stage} {p['tasks_done']}/{p['tasks_total'] if p['tasks_total'] is not None else '?'}"
    return state


def cmd_jobs(args) -> int:
    if not 1 <= args.limit <= 500:
        raise CliError(f"--limit must be in [1, 500], got {args.limit}")
    params = {"limit": args.limit, **({"state": args.state} if args.state else {})}
    with client(args) as c:
        page = c.json("GET", "/v1/jobs", fields=("jobs", "total"), params=params)
    # PRIORITY: the order workers take jobs in (highest first), which the table did not show: a
    # job sitting queued behind another's could not be told from one of the same priority
    rows = [("ID", "STATE", "PRIORITY", "PROGRESS", "PREDICTED", "ELAPSED")]
    for st in page["jobs"]:
        err = st.get("predicted_error")
        rows.append((st["id"], st["state"], str(st["priority"]), progress_text(st),
                     f"{err:.3g}" if err is not None else "-", duration(st['elapsed'])))
    print_table(rows)
    print(f"{len(page['jobs'])} of {page['total']} jobs")
    return 0


def cmd_workers(args) -> int:
    with client(args) as c:
        workers = c.json("GET", "/v1/workers", fields=("workers",))["workers"]
    if args.json:
        print(json.dumps(workers, indent=2))
        return 0
    rows = [("NAME", "STATE", "JOB", "TASK", "TASKS DONE", "HEARTBEAT")]
    for w in workers:
        rows.append((w["name"], w["state"], w["job"] or "-", w["task"] or "-", str(w["tiles_done"]),
                     f"{w['heartbeat_age']:.1f} s ago"))
    print_table(rows)
    live = sum(w["state"] not in (*keys.WORKER_ENDED, "lost") for w in workers)
    print(f"{len(workers)} workers, {live} live")
    return 0


def print_table(rows: list[tuple[str, ...]]) -> None:
    """Rows of text in left-aligned columns, the first row the header."""
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        print("  ".join(v.ljust(w) for v, w in zip(r, widths)).rstrip())


def cmd_status(args) -> int:
    with client(args) as c:
        st = c.json("GET", job_path(args.id), fields=STATUS)
    if args.json:
        print(json.dumps(st, indent=2))
        return 0
    spec = st["spec"]
    asked = (f"tolerance {spec['tolerance']['mode']} {spec['tolerance']['value']:g}" if spec.get("tolerance")
             else f"{spec.get('spp')} spp")
    print(f"job {st['id']}: {st['state']} ({progress_text(st)}), {asked}, {st['width']}x{st['height']}, "
          f"priority {st['priority']}")
    for stage, p in st["progress"].items():
        total = p["tasks_total"] if p["tasks_total"] is not None else "?"
        predicted = f" of {p['rays_predicted']} predicted" if p.get("rays_predicted") else ""
        print(f"  {stage}: {p['tasks_done']}/{total} tasks, {p['rays_done']} rays{predicted}")
    if st.get("predicted_error") is not None:
        print(f"  predicted error: {st['predicted_error']:.4g}")
    if st.get("eta") is not None:
        print(f"  ETA: {st['eta']:.0f} s")
    print(f"  elapsed: {duration(st['elapsed'])}")
    if st.get("error"):
        print(f"  error: {st['error']}")
    return 0


def cmd_cancel(args) -> int:
    with client(args) as c:
        st = c.json("DELETE", job_path(args.id), fields=STATUS)
    print(f"job {st['id']}: {st['state']}")
    return 0
