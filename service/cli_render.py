"""`tolfarm render`: the embedded default, pilot and final in this process on all cores, no Redis.

    tolfarm render SCENE --spp 64 -o out.exr                          uniform path tracing
    tolfarm render SCENE --tolerance 0.02 [--mode pixel_relative] -o out/   render to a tolerance
"""
from __future__ import annotations

import json
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np
from pydantic import ValidationError
from tqdm import tqdm

from renderer.budget import BudgetSettings
from renderer.pilot_rounds import MAX_PILOT_SPP
from renderer.scene import MAX_DEPTH
from service.cli import CliError, clear_rate_maps, duration, make_folder, path_argument, pydantic_message, warn
from service.client.scene_files import add_scene_arguments, read_scene_file, scene_error

# --max-rays' default: ~1e5 s at the ~10 M rays/s of this machine's 2 cores (the farm's own cap,
# service.settings.max_rays, is 1e13 over many hosts)
MAX_RAYS = 1e12

# --spp's cap: the renderer's own cap of camera samples per pixel (the farm's MAX_SPP default)
MAX_SPP = BudgetSettings().n_max

MODES = ("pixel_absolute", "pixel_relative", "image_relmse")


def register(sub) -> None:
    p = sub.add_parser("render", help="render a scene locally (no Redis, no server)")
    p.add_argument("scene", type=path_argument, help="scene file: tolfarm JSON (docs/scene.schema.json), Mitsuba 3 "
                                            "XML or a Mitsuba 3 dict as JSON; meshes it names are read beside it")
    add_scene_arguments(p)
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--spp", type=int, help="uniform path tracing with this many camera samples per pixel")
    what.add_argument("--tolerance", type=float, help="render to this error (see --mode)")
    p.add_argument("--mode", choices=MODES, default=None, help="tolerance mode (default pixel_relative)")
    p.add_argument("--floor", type=float, default=None,
                   help="relative modes: the pixel value below which they stop being relative (default 0.1, "
                        "for values of order 1; a scene in physical units sets its own dark level)")
    p.add_argument("-o", "--out", type=path_argument, required=True,
                   help="--spp: an .exr or .png file; --tolerance: a folder for all outputs")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="default: every core this process may use")
    p.add_argument("--pilot-spp", type=int, default=None, help="pilot camera samples per pixel")
    p.add_argument("--max-depth", type=int, default=None, help="override the scene's max_depth")
    p.add_argument("--max-rays", type=float, default=None,
                   help=f"refuse a --tolerance plan predicting more rays (default {MAX_RAYS:.0e}, about a day on 2 cores)")
    p.add_argument("--no-nee", action="store_true",
                   help="pure path tracing: no next-event estimation (the paper's setting)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def _load(path: Path, fmt: str | None = None, defines: list[str] | None = None):
    from renderer.geometry import compile_scene
    from renderer.scene import SceneError

    # not renderable: compile_scene refuses and warns the same, without triangulating twice
    imported = read_scene_file(path, fmt, defines, renderable=False).imported  # CliError naming what is wrong
    for w in imported.warnings:
        warn(w)
    try:
        compiled = compile_scene(imported.scene)
    except SceneError as exc:
        raise scene_error(path, exc) from None
    for w in compiled.warnings:
        warn(w)
    return imported.scene, compiled


class _Progress:
    """The render's progress bar, in rays. A tolerance job's total is unknown until the plan
    predicts it (planned); the verification round's top-up then adds its own prediction: the
    plan's rays per camera sample of the pixels it renders, scaled by what the final stage
    measured against the plan's prediction for its own tasks (the final stage's mean rays per
    sample under-predicted a top-up that goes to the expensive pixels, 1.52 G against 1.65 G
    on the Cornell box at pixel_relative 0.01, and the bar ran past its total)."""

    def __init__(self, disabled: bool, file=None):
        self.bar = tqdm(total=0, unit="ray", unit_scale=True, disable=disabled, dynamic_ncols=True, file=file)
        self.stage = ""
        self.cost: np.ndarray | None = None  # the plan's rays per camera sample (n,), once planned
        self.final_rays = 0.0  # the final stage's rays so far, measured
        self.final_predicted = 0.0  # ... and as the plan predicted them

    def planned(self, plan) -> None:
        self.cost = np.maximum(plan.cost_sample, 1.0)
        self.bar.total = int(self.bar.n + plan.total_rays)

    def _predicted(self, task) -> float:
        return float(np.dot(task.sample_count, self.cost[task.pixels]))

    def update(self, stage: str, task, result, tasks) -> None:
        if self.stage != stage:
            self.stage = stage
            self.bar.set_description(stage)
            if stage == "topup" and self.cost is not None:  # the verification round asked for more
                scale = self.final_rays / self.final_predicted if self.final_predicted > 0 else 1.0
                self.bar.total = int(self.bar.n + scale * sum(self._predicted(t) for t in tasks))
        rays = int(result.sums.rays.sum())
        if stage == "final" and self.cost is not None:
            self.final_rays += rays
            self.final_predicted += self._predicted(task)
        self.bar.update(rays)
        if self.bar.total is not None and self.bar.n > self.bar.total:  # a prediction is only that
            self.bar.total = self.bar.n
            self.bar.refresh()


def run(args) -> int:
    from renderer.tracer import TraceSettings

    if args.spp is not None and not 1 <= args.spp <= MAX_SPP:
        raise CliError(f"--spp must be in [1, {MAX_SPP}] (the renderer's cap of camera samples per pixel), "
                       f"got {args.spp}")
    if args.threads is not None and args.threads < 1:
        raise CliError(f"--threads must be >= 1, got {args.threads}")
    if not 0 <= args.seed < 2**63:
        raise CliError(f"--seed must be in [0, 2^63), got {args.seed}")
    # --tolerance's flags given to a --spp render are refused, not ignored (--mode and --max-rays
    # were, silently: a uniform render has no plan to cap; a bad-input sweep, session 33)
    for flag, value in (("--pilot-spp", args.pilot_spp), ("--floor", args.floor), ("--mode", args.mode),
                        ("--max-rays", args.max_rays)):
        if value is not None and args.spp is not None:
            raise CliError(f"{flag} is for --tolerance renders")
    args.mode = args.mode or "pixel_relative"
    args.max_rays = MAX_RAYS if args.max_rays is None else args.max_rays
    if not args.max_rays >= 1:  # NaN too
        raise CliError(f"--max-rays must be >= 1, got {args.max_rays}")
    if args.pilot_spp is not None and args.pilot_spp > MAX_PILOT_SPP:  # below 2: JobSettings says
        raise CliError(f"--pilot-spp must be at most {MAX_PILOT_SPP} (as a farm job's pilot.spp), got {args.pilot_spp}")
    job = _job_settings(args) if args.tolerance is not None else None
    if args.max_depth is not None and not 1 <= args.max_depth <= MAX_DEPTH:
        raise CliError(f"--max-depth must be in [1, {MAX_DEPTH}] (as a scene's max_depth), got {args.max_depth}")
    prepare_out(args.out, folder=job is not None)  # before the render: a bad -o must not cost one
    scene, compiled = _load(args.scene, args.format, args.defines)
    trace = TraceSettings(max_depth=args.max_depth or scene.max_depth, nee=not args.no_nee)
    _load_kernels(not args.no_progress)
    if job is None:
        return _interruptible(lambda: _uniform(args, compiled, trace), not args.no_progress)
    return _interruptible(lambda: _tolerance(args, compiled, trace, job), not args.no_progress)


def _interruptible(work, bar: bool):
    """work() on a thread of its own while this, the main thread, waits for it: Python takes
    Ctrl-C on the main thread alone, between bytecodes, and a render task is one numba call of up
    to tens of seconds, so a render used to go on for them after Ctrl-C (19 s in a 256^2 job),
    or the interrupt surfaced inside the kernel's call as a wall of SystemErrors (exit 1). On
    Ctrl-C: tolfarm's one line and exit 130 at once, by os._exit: nothing is held that must be
    handed back, and interpreter shutdown would wait for the rendering threads' tasks."""
    done: dict = {}

    def run() -> None:
        try:
            done["value"] = work()
        except BaseException as exc:  # raised on the main thread below
            done["error"] = exc

    th = threading.Thread(target=run, name="render", daemon=True)
    th.start()
    try:
        while th.is_alive():
            th.join(0.1)
    except KeyboardInterrupt:
        print(("\n" if bar else "") + "tolfarm render: interrupted", file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(130)
    if "error" in done:
        raise done["error"]
    return done["value"]


def _load_kernels(say: bool) -> None:
    """Load (the first time: compile, about a minute) every kernel before the progress bar starts:
    a first run spent that compiling inside its first task with the bar at 0 and nothing said. Once
    cached this is the same ~0.5 s the render would spend loading them (renderer.warmup)."""
    from renderer.warmup import warm_up

    if say:
        print("loading the renderer's kernels (compiled on the first run only, about a minute) ...",
              end=" ", file=sys.stderr, flush=True)
    seconds = warm_up()["seconds"]
    if say:
        print(duration(seconds), file=sys.stderr, flush=True)


def _job_settings(args):
    """The tolerance job of --tolerance/--mode/--pilot-spp; CliError naming the bad flag."""
    from renderer.budget import Tolerance
    from renderer.job import JobSettings
    from renderer.pilot_rounds import exact_pilot

    try:
        tol = Tolerance(mode=args.mode, value=args.tolerance)
    except ValidationError as exc:
        raise CliError("; ".join(f"--{'mode' if e['loc'] == ('mode',) else 'tolerance'}: "
                                 f"{pydantic_message(e)}" for e in exc.errors())) from None
    kw = {} if args.pilot_spp is None else exact_pilot(args.pilot_spp)  # an explicit --pilot-spp is the first round
    if args.floor is not None:
        if args.mode == "pixel_absolute":
            raise CliError("--floor is for the relative modes (pixel_relative, image_relmse); "
                           "pixel_absolute's bound is in radiance already")
        try:
            kw["budget"] = BudgetSettings.with_floor(args.floor)
        except ValueError as exc:
            raise CliError(f"--floor: {exc}") from None
    try:
        return JobSettings(tolerance=tol, **kw)
    except ValueError as exc:  # JobSettings' own checks: only --pilot-spp reaches them from here
        raise CliError(f"--pilot-spp: {exc}") from None


def prepare_out(out: Path, folder: bool) -> None:
    """Check -o, and make the folders it needs, before anything is rendered: a CliError naming
    what is wrong. folder: --tolerance renders write a folder (out and out/maps), --spp one file."""
    if folder and out.suffix.lower() in (".exr", ".png"):
        raise CliError(f"-o is a folder for --tolerance renders (image, error map, rate maps), got {out}")
    if not folder and out.suffix.lower() not in (".exr", ".png"):
        raise CliError(f"-o must end in .exr or .png for --spp renders, got {out}")
    try:
        is_dir = out.is_dir()
    except OSError as exc:  # a name longer than the file system's limit, a path through a file
        raise CliError(f"-o {out}: {exc.strerror or exc}") from None
    if not folder and is_dir:
        raise CliError(f"-o {out} is a folder; give the image's file name")
    make_folder(out / "maps" if folder else out.parent)


def _written(out: Path, write) -> None:
    """Run write(); an OSError (disk full, folder removed meanwhile) as a CliError naming out, and
    so an encoder's RuntimeError (OpenEXR's, which service.images.write_exr no longer lets open files)."""
    try:
        write()
    except OSError as exc:
        raise CliError(f"cannot write {exc.filename or out}: {exc.strerror or exc}") from None
    except RuntimeError as exc:
        raise CliError(f"cannot write {out}: {exc}") from None


def _uniform(args, compiled, trace) -> int:
    from renderer.tasks import merge_rendered, uniform_tasks
    from service.images import write_exr, write_png

    suffix = args.out.suffix.lower()
    W, H = compiled.camera.width, compiled.camera.height
    tasks = uniform_tasks(W, H, args.spp)
    progress = _Progress(args.no_progress)
    progress.bar.total = int(W * H * args.spp * 6)  # rough: ~6 rays per camera sample in a closed room
    t0 = time.perf_counter()
    sums, _ = merge_rendered(compiled, tasks, args.seed, W * H, trace, args.threads,
                             lambda t, r: progress.update("render", t, r, tasks))
    progress.bar.close()
    img = sums.image().reshape(H, W, 3)
    _written(args.out, lambda: (write_exr if suffix == ".exr" else write_png)(args.out, img))
    dt = time.perf_counter() - t0
    print(f"{args.out}: {W}x{H}, {args.spp} spp, {sums.rays.sum() / dt / 1e6:.2f} Mrays/s, {duration(dt)}")
    return 0


def _tolerance(args, compiled, trace, job) -> int:
    from renderer.local import render_to_tolerance

    progress = _Progress(args.no_progress)
    bar = progress.bar
    bar.total = None  # unknown until the pilot is done and the plan predicts it
    W, H = compiled.camera.width, compiled.camera.height

    def scheduled(sched, tasks) -> None:  # the pilot is done: now the total work is known
        plan = sched.plan
        if plan.total_rays > args.max_rays:  # before the final stage: nothing is running
            raise CliError(f"the plan predicts {plan.total_rays:.3g} rays, over --max-rays {args.max_rays:.3g}: "
                           "raise the tolerance or --max-rays")
        if plan.n_at_max and plan.predicted_error > args.tolerance:
            # through the bar, which owns the terminal's line: a plain print was glued to it
            # ("pilot: : 0.00ray [00:00, ?ray/s]note: ...")
            tqdm.write(f"note: {plan.n_at_max} pixels need more than the cap of {job.budget.n_max} camera samples: "
                       f"the predicted {args.mode} is {plan.predicted_error:.3g}, not the {args.tolerance:.3g} asked for",
                       file=sys.stderr)
        progress.planned(plan)
        bar.set_postfix_str(f"predicted {args.mode} {sched.plan.predicted_error:.3g}")
        bar.refresh()

    res = render_to_tolerance(compiled, job, args.seed, trace, args.threads, progress.update, scheduled)
    bar.total = bar.n  # the verification round ends the job where it does, not at the prediction
    bar.close()
    out: Path = args.out
    _written(out, lambda: _write_outputs(out, res, W, H))
    s = res.summary
    v, t = s["verify"], s["times_s"]
    two = v["first_round_camera_samples"] < s["final_predicted"]["camera_samples"]  # renderer.reallocate
    if two:
        added = (f"{v['extra_camera_samples']} samples where the first round measured them needed"
                 if v["extra_camera_samples"] else "no samples added: the first round met the target")
        tail = (f" (first round, {v['first_round_camera_samples']} samples) + second round {duration(t['verify'])} "
                f"({added})")
    elif v["extra_camera_samples"]:
        tail = (f" + top-up {duration(t['verify'])} (measured error {v['factor']:.2f}x the target, "
                f"{v['extra_camera_samples']} samples added)")
        if v["factor"] > job.verify.max_factor:
            # the round scales N by at most max_factor (renderer.verify), so the line alone read as
            # a job brought to its target when 1x128 Cornell at relMSE 0.01 measured 4.78x (session 35)
            print(f"note: the verification round measured the error {v['factor']:.3g}x the target and scales "
                  f"the samples by at most {job.verify.max_factor:g}x: expect about "
                  f"{v['factor'] / job.verify.max_factor:.2g}x the target", file=sys.stderr)
    else:
        tail = ""
    print(f"{out}: predicted {args.mode} {s['tolerance']['predicted_error']:.4g}, "
          f"{s['final']['camera_samples'] / (W * H):.1f} camera samples per pixel, "
          f"pilot {duration(t['pilot'])} + scheduling {duration(t['scheduling'])} + final {duration(t['final'])}" + tail
          + f"; {duration(t['total'])} in all")
    return 0


def _write_outputs(out: Path, res, W: int, H: int) -> None:
    """The job's files, as `tolfarm fetch` writes a farm job's (README, "Rendering to a tolerance")."""
    from service.images import count_map_png, rate_map_png, write_exr, write_file, write_png

    write_exr(out / "image.exr", res.out.image)
    write_png(out / "image.png", res.out.image)
    write_exr(out / "error.exr", np.repeat(res.out.stderr_predicted[:, :, None], 3, axis=2))
    write_file(out / "maps" / "samples.png", count_map_png(res.out.samples.astype(np.float64)))
    write_file(out / "maps" / "rays.png", count_map_png(res.final.rays.reshape(H, W).astype(np.float64)))
    clear_rate_maps(out / "maps")
    for i in range(res.out.rates.shape[2]):
        write_file(out / "maps" / f"r{i + 1}.png", rate_map_png(res.out.rates[:, :, i]))
    write_file(out / "summary.json", json.dumps(res.summary, indent=2).encode())
