"""`tolfarm render SCENE --tolerance ...`: the embedded default, in-process, end to end."""
from __future__ import annotations

import json

import pytest
from conftest import example_doc

from service.cli import duration, main


def test_render_to_a_tolerance_writes_every_output_and_reports_the_verification_round(tmp_path, capsys):
    scene = tmp_path / "gap_room.json"
    scene.write_text(json.dumps(example_doc("gap_room", 24)))  # the pilot under-predicts it: a top-up
    out = tmp_path / "out"
    (out / "maps").mkdir(parents=True)
    for old in ("r7.png", "rim.png"):  # a deeper job's rate map rendered here before, and a user's file
        (out / "maps" / old).write_bytes(b"old")
    code = main(["render", str(scene), "--tolerance", "0.02", "--mode", "image_relmse", "--seed", "1",
                 "-o", str(out), "--no-progress"])
    printed = capsys.readouterr().out
    assert code == 0
    for name in ("image.exr", "image.png", "error.exr", "summary.json", "maps/samples.png", "maps/rays.png",
                 "maps/r1.png"):  # the files `tolfarm fetch` writes for a farm job
        assert (out / name).stat().st_size > 0, name
    summary = json.loads((out / "summary.json").read_text())
    assert sorted(p.name for p in (out / "maps").glob("r[0-9]*.png")) == [f"r{i}.png" for i in range(1, summary["levels"] + 1)]
    assert (out / "maps" / "rim.png").read_bytes() == b"old"
    v = summary["verify"]
    assert v["extra_camera_samples"] > 0 and v["factor"] > 1.05
    # two rounds (renderer.reallocate): about half the plan, then the top-up where it is needed
    first = v["first_round_camera_samples"]
    assert first < 0.6 * summary["final_predicted"]["camera_samples"]
    assert summary["final"]["camera_samples"] == first + v["extra_camera_samples"]
    assert "second round" in printed and f"{v['extra_camera_samples']} samples where" in printed
    assert summary["pilot"]["rounds"] == 1
    t = summary["times_s"]
    # in ms below a second: '0.00 s' at two decimals for a scheduling stage of 3 ms
    assert f"scheduling {duration(t['scheduling'])} +" in printed and f"; {duration(t['total'])} in all" in printed
    assert " 0.00 s" not in printed


def test_render_says_it_loads_the_kernels_before_its_progress_bar(tmp_path, capsys):
    """A first run compiles for about a minute: the user is told before the bar starts (and never with
    --no-progress, which scripts use)."""
    scene = tmp_path / "box.json"
    scene.write_text(json.dumps(example_doc("cornell", 8)))
    assert main(["render", str(scene), "--spp", "1", "-o", str(tmp_path / "a.png")]) == 0
    err = capsys.readouterr().err
    said = err.index("loading the renderer's kernels (compiled on the first run only")
    assert said < err.index("render:"), err  # before the progress bar
    assert main(["render", str(scene), "--spp", "1", "-o", str(tmp_path / "b.png"), "--no-progress"]) == 0
    assert "loading" not in capsys.readouterr().err


def test_render_refuses_a_plan_over_max_rays_and_says_when_the_tolerance_is_out_of_reach(tmp_path, capsys):
    # audit: a tolerance of 1e-300 planned 5e9 rays on a 16^2 image and ran on without a word;
    # an image_relmse plan capped at n_max said nothing either
    import re

    scene = tmp_path / "box.json"
    scene.write_text(json.dumps(example_doc("cornell", 3)))
    assert main(["render", str(scene), "--tolerance", "1e-30", "--mode", "pixel_absolute", "--max-rays", "1e6",
                 "-o", str(tmp_path / "a"), "--no-progress"]) == 2
    assert re.search(r"the plan predicts .* rays, over --max-rays 1e\+06: raise the tolerance", capsys.readouterr().err)
    assert not (tmp_path / "a" / "image.exr").exists()
    # below renderer.budget.MIN_TOLERANCE it was rendered, and numpy's overflow warning printed
    assert main(["render", str(scene), "--tolerance", "1e-300", "--mode", "pixel_absolute",
                 "-o", str(tmp_path / "a"), "--no-progress"]) == 2
    assert "--tolerance: tolerance value must be at least 1e-30" in capsys.readouterr().err
    assert main(["render", str(scene), "--tolerance", "1e-9", "--mode", "image_relmse", "--max-rays", "1e9",
                 "-o", str(tmp_path / "b"), "--no-progress", "--pilot-spp", "4"]) == 0
    err = capsys.readouterr().err
    assert "note: 9 pixels need more than the cap of" in err and "not the 1e-09 asked for" in err
    # with the progress bar on, the note is a line of its own, not glued to the bar's
    assert main(["render", str(scene), "--tolerance", "1e-9", "--mode", "image_relmse", "--max-rays", "1e9",
                 "-o", str(tmp_path / "c"), "--pilot-spp", "4"]) == 0
    lines = re.split(r"[\r\n]", capsys.readouterr().err)
    assert any(line.startswith("note: 9 pixels need more than the cap of") for line in lines)


def test_render_flag_errors_name_the_flag(tmp_path, capsys):
    import re

    scene = tmp_path / "box.json"
    scene.write_text(json.dumps(example_doc("cornell", 3)))
    for args, message in ((["--tolerance", "0.1", "--pilot-spp", "1"], r"^--pilot-spp: pilot_spp must be >= 2"),
                          (["--tolerance", "1e40"], r"^--tolerance: tolerance value must be at most"),
                          (["--spp", "1", "--max-depth", "5000"], r"^--max-depth must be in \[1, 1024\]"),
                          (["--tolerance", "0.1", "--floor", "0"], r"^--floor: floor must be in \[1e-100, 1e\+15\]"),
                          (["--tolerance", "0.1", "--floor", "nan"], r"^--floor: floor must be in"),
                          (["--tolerance", "0.1", "--mode", "pixel_absolute", "--floor", "1"],
                           r"^--floor is for the relative modes"),
                          (["--spp", "1", "--floor", "1"], r"^--floor is for --tolerance renders"),
                          # ignored silently until session 33
                          (["--spp", "1", "--mode", "image_relmse"], r"^--mode is for --tolerance renders"),
                          (["--spp", "1", "--max-rays", "1e6"], r"^--max-rays is for --tolerance renders")):
        out = tmp_path / "x.png" if "--spp" in args else tmp_path / "x"
        assert main(["render", str(scene), *args, "-o", str(out)]) == 2
        assert re.match("tolfarm render: error: " + message.lstrip("^"), capsys.readouterr().err), args


def test_render_refuses_bad_files_paths_and_counts_in_one_line(tmp_path, capsys):
    """Each a CliError (exit 2, one line naming what is wrong), never a traceback: counts past the
    renderer's caps (they overflowed numpy's int64), scene files that are not a JSON object or
    not a regular file or not parseable, a name longer than the file system takes, an EXR the writer cannot
    open (found by a bad-input sweep, session 26), and outputs on a full disk."""
    import re

    scene = tmp_path / "box.json"
    scene.write_text(json.dumps(example_doc("cornell", 3)))
    text = tmp_path / "text.json"
    text.write_text('"a scene"')
    blocked = tmp_path / "blocked"
    (blocked / "image.exr").mkdir(parents=True)  # the tolerance render's image.exr cannot be opened
    long_name = tmp_path / ("a" * 300 + ".png")
    full = tmp_path / "full"  # each output a link to /dev/full, whose writes fail with ENOSPC
    (full / "tol" / "maps").mkdir(parents=True)
    for name in ("x.exr", "x.png", "tol/image.exr"):
        (full / name).symlink_to("/dev/full")
    digits = tmp_path / "digits.json"
    digits.write_text('{"max_depth": ' + "9" * 5000 + "}")
    nul = tmp_path / "nul.json"
    nul.write_text(json.dumps({**example_doc("cornell", 3), "shapes": [
        {"type": "mesh_file", "file": "a\u0000.obj", "material": "white"}]}))
    many = tmp_path / "many.json"
    many.write_text(json.dumps({**example_doc("cornell", 3), "shapes": [
        {"type": "mesh", "vertices": [["x", "y", "z"]] * 20_000, "faces": [[0, 1, 2]], "material": "white"}]}))
    dangling = tmp_path / "dangling"
    dangling.symlink_to(tmp_path / "nowhere")
    deep = tmp_path / "deep.json"
    deep.write_text('{"a":' * 100_000 + "0" + "}" * 100_000)
    for argv, message in (
            ([str(scene), "--spp", "99999999999999999999", "-o", str(tmp_path / "x.png")],
             r"--spp must be in \[1, 1048576\]"),
            ([str(scene), "--tolerance", "0.1", "--pilot-spp", "99999999999999999999", "-o", str(tmp_path / "p")],
             r"--pilot-spp must be at most 4096"),
            ([str(text), "--spp", "1", "-o", str(tmp_path / "x.png")], r".*text.json: a scene is a JSON object, not a string$"),
            (["/dev/zero", "--spp", "1", "-o", str(tmp_path / "x.png")], r"scene file /dev/zero is not a regular file$"),
            # json.loads' ValueError and RecursionError (tracebacks until session 33)
            ([str(digits), "--spp", "1", "-o", str(tmp_path / "x.png")],
             r".*digits.json: not valid JSON: a number has more than 4300 digits$"),
            ([str(deep), "--spp", "1", "-o", str(tmp_path / "x.png")], r".*deep.json: not valid JSON: nested too deeply$"),
            ([str(many), "--spp", "1", "-o", str(tmp_path / "x.png")],  # 60 000 problems: one line of 3.6 MB
             r".*many.json: shapes.0.vertices.0.0: Input should be a valid number; .*; and 59990 more$"),
            ([str(nul), "--spp", "1", "-o", str(tmp_path / "x.png")],
             # a ValueError until session 33; the scene and shape named since session 35
             r".*nul.json: shapes.0: cannot read mesh file '.*a\\x00.obj': a file name has no NUL character$"),
            ([str(scene), "--spp", "1", "-o", str(long_name)], r"-o .*: File name too long$"),
            # a full disk: the EXR written through OpenEXR's own file was said written (session 34)
            ([str(scene), "--spp", "1", "-o", str(full / "x.exr")], r"cannot write .*x.exr: No space left on device$"),
            ([str(scene), "--spp", "1", "-o", str(full / "x.png")], r"cannot write .*x.png: No space left on device$"),
            ([str(scene), "--tolerance", "0.5", "--no-progress", "-o", str(full / "tol")],
             r"cannot write .*tol/image.exr: No space left on device$"),  # it named the folder alone
            ([str(scene), "--tolerance", "0.5", "--no-progress", "-o", str(blocked)],
             r"cannot write .*blocked/image.exr: Is a directory$"),
            # the file in the way named ('cannot create folder .../box.json/maps: Not a directory'
            # until session 35), and a link to nowhere
            ([str(scene), "--tolerance", "0.5", "-o", str(scene)],
             f"-o: cannot create folder {scene}/maps: {scene} is a file$"),
            ([str(scene), "--spp", "1", "-o", str(scene / "a" / "x.png")],
             f"-o: cannot create folder {scene}/a: {scene} is a file$"),
            ([str(scene), "--tolerance", "0.5", "-o", str(dangling / "out")],
             f"-o: cannot create folder {dangling}/out/maps: {dangling} is a link to {tmp_path}/nowhere, "
             "which does not exist$"),
    ):
        assert main(["render", *argv]) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert err and re.match("tolfarm render: error: " + message, err[-1]), (argv, err)
        assert not any("Traceback" in line for line in err)


def test_the_progress_bars_total_predicts_the_top_up_and_is_never_passed():
    """The bar's total after the plan is the plan's rays; when the verification round's top-up
    starts, the total grows by its prediction (the plan's cost of its pixels, scaled by the
    final stage's measured over predicted rays), within 25% of the rays it then takes; the
    count never runs past the total."""
    import io

    from conftest import example_scene
    from renderer.budget import Tolerance
    from renderer.job import JobSettings
    from renderer.local import render_to_tolerance
    from service.cli_render import _Progress

    scene = example_scene("cornell", 48)
    job = JobSettings(tolerance=Tolerance(mode="pixel_relative", value=0.05))
    progress = _Progress(False, file=io.StringIO())
    seen = {}

    def update(stage, task, result, tasks):
        if stage == "topup" and "start" not in seen:
            seen["start"] = progress.bar.n
            progress.update(stage, task, result, tasks)
            seen["predicted"] = progress.bar.total - seen["start"]
        else:
            progress.update(stage, task, result, tasks)
        assert progress.bar.total is None or progress.bar.n <= progress.bar.total

    res = render_to_tolerance(scene, job, 3, progress=update, on_schedule=lambda s, t: progress.planned(s.plan))
    assert res.summary["verify"]["extra_camera_samples"] > 0 and "start" in seen
    topup = progress.bar.n - seen["start"]
    assert 0.75 < seen["predicted"] / topup < 1.25, (seen, topup)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("mode", ["--spp", "--tolerance"])
def test_ctrl_c_stops_a_render_at_once_with_one_line_and_exit_130(tmp_path, mode):
    """Ctrl-C (SIGINT) mid-render: a render task is one numba call, and Python takes the signal
    on the main thread between bytecodes, so the render went on for its tasks' length (50 s on a
    64^2 box at 50 000 spp; 19 s in a 256^2 image_relmse job) or the interrupt surfaced inside
    the kernel's call as a wall of SystemErrors with exit 1. Now: one line, exit 130, at once."""
    import signal
    import subprocess
    import time

    from conftest import PYTHON, child_env

    scene = tmp_path / "box.json"
    scene.write_text(json.dumps(example_doc("cornell", 64)))
    what = ["--spp", "50000", "-o", str(tmp_path / "x.png")] if mode == "--spp" else \
        ["--tolerance", "1e-6", "--mode", "image_relmse", "-o", str(tmp_path / "out")]
    proc = subprocess.Popen([PYTHON, "-m", "service", "render", str(scene), *what], env=child_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            # Ctrl-C's default action, whatever this process was started with (a
                            # shell's background job ignores SIGINT, and its children inherit that)
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        said = b""
        while not said.endswith(b"\n"):  # "loading the renderer's kernels ... 480 ms"
            said += proc.stderr.read(1) or pytest.fail(f"render ended before its kernels loaded: {said!r}")
        time.sleep(1.5)  # into the rendering (the pilot of the tolerance job ends after ~1 s)
        proc.send_signal(signal.SIGINT)
        t0 = time.monotonic()
        out, err = proc.communicate(timeout=30)
        took = time.monotonic() - t0
    finally:
        proc.kill()
        proc.wait()
    err = err.decode()
    assert proc.returncode == 130 and err.endswith("tolfarm render: interrupted\n"), (proc.returncode, err[-2000:])
    assert "Traceback" not in err and "Error" not in err
    assert took < 2.0, took


@pytest.mark.timeout(120)
def test_a_reader_that_has_gone_is_no_traceback(tmp_path):
    """`tolfarm status ID --json | head -3`, `tolfarm render ... | true`: stdout's reader gone,
    the command printed a BrokenPipeError's traceback. Now nothing on stderr, exit 141 (what a
    shell reports for a program SIGPIPE stopped), and what was to be written is written."""
    import os
    import subprocess

    from conftest import PYTHON, child_env

    scene = tmp_path / "box.json"
    scene.write_text(json.dumps(example_doc("cornell", 4)))
    read, write = os.pipe()
    os.close(read)  # every write to the pipe now fails with EPIPE
    try:
        proc = subprocess.run([PYTHON, "-m", "service", "render", str(scene), "--spp", "1", "--no-progress",
                               "-o", str(tmp_path / "x.png")], env=child_env(), stdout=write,
                              stderr=subprocess.PIPE, text=True, timeout=100)
    finally:
        os.close(write)
    assert (proc.returncode, proc.stderr) == (141, "")
    assert (tmp_path / "x.png").read_bytes().startswith(b"\x89PNG")


def test_warnings_go_to_stderr_and_stdout_holds_the_result_alone(tmp_path, capsys):
    """A warning about the scene (here a zero-area quad) was printed on stdout, down a pipe meant
    for the command's result; a reader gone then stopped the render before it wrote its image."""
    doc = example_doc("cornell", 4)
    doc["shapes"].append({"type": "quad", "corner": [0, 0, 0], "edge_u": [1, 0, 0], "edge_v": [2, 0, 0],
                          "material": "white"})
    scene = tmp_path / "box.json"
    scene.write_text(json.dumps(doc))
    assert main(["render", str(scene), "--spp", "1", "--no-progress", "-o", str(tmp_path / "x.png")]) == 0
    out, err = capsys.readouterr()
    n = len(doc["shapes"]) - 1
    assert err == f"warning: shapes.{n} (quad): dropped 2 of 2 degenerate (zero-area) triangles\n"
    assert out.startswith(f"{tmp_path / 'x.png'}: 4x4, 1 spp, ") and len(out.splitlines()) == 1


@pytest.mark.parametrize("argv, said", [
    (["render", "SCENE", "--spp", "1", "-o", ""], "tolfarm render: error: argument -o/--out: an empty path"),
    (["render", "", "--spp", "1", "-o", "x.png"], "tolfarm render: error: argument scene: an empty path"),
    (["submit", "", "--spp", "1"], "tolfarm submit: error: argument scene: an empty path"),
    (["fetch", "f" * 32, "-o", ""], "tolfarm fetch: error: argument -o/--out: an empty path"),
])
def test_an_empty_path_is_refused_as_one(argv, said, tmp_path, capsys):
    """-o "$OUT" with OUT unset: Path("") is ".", and it was refused as '-o must end in .exr or
    .png for --spp renders, got .' (a tolerance render wrote into the current folder); an empty
    scene as 'scene file . is a directory'."""
    scene = tmp_path / "box.json"
    scene.write_text(json.dumps(example_doc("cornell", 3)))
    with pytest.raises(SystemExit) as info:
        main([str(scene) if a == "SCENE" else a for a in argv])
    assert info.value.code == 2 and capsys.readouterr().err.splitlines()[-1] == said


def test_a_second_round_that_adds_nothing_says_so(tmp_path, capsys):
    """A pixel_absolute job in two rounds whose first round measured the target met: the closing
    line said '(0 samples where the first round measured them needed)'."""
    scene = tmp_path / "box.json"
    scene.write_text(json.dumps(example_doc("cornell", 32)))
    out = tmp_path / "out"
    code = main(["render", str(scene), "--tolerance", "0.1", "--mode", "pixel_absolute", "-o", str(out),
                 "--no-progress"])
    printed = capsys.readouterr().out
    v = json.loads((out / "summary.json").read_text())["verify"]
    assert code == 0 and v["extra_camera_samples"] == 0 and v["factor"] < 1, v
    assert (f"(first round, {v['first_round_camera_samples']} samples) + second round " in printed
            and " (no samples added: the first round met the target); " in printed), printed
    assert "0 samples where" not in printed


def test_the_narrowest_field_of_view_renders_and_a_narrower_one_is_refused(tmp_path, capsys):
    """vfov_deg 5e-324 (the smallest float over 0) has a zero tangent: a tolerance render died in
    the emitter outlines' projection with a ZeroDivisionError traceback (an extreme-input sweep,
    session 35). Now the scene is refused naming the field, and the narrowest view allowed renders
    to the end with finite outputs."""
    import numpy as np

    from service.images import read_exr

    for vfov, code in ((5e-324, 2), (1e-20, 0)):
        doc = example_doc("cornell", 4)
        doc["camera"]["vfov_deg"] = vfov
        scene = tmp_path / f"fov{vfov}.json"
        scene.write_text(json.dumps(doc))
        out = tmp_path / f"out{vfov}"
        assert main(["render", str(scene), "--tolerance", "0.1", "--no-progress", "-o", str(out)]) == code
        err = capsys.readouterr().err
        assert "Traceback" not in err
        if code:
            assert err.strip().splitlines()[-1] == (
                f"tolfarm render: error: {scene}: camera.vfov_deg: vfov_deg must be at least 1e-20 degrees "
                "(a narrower view's tangent underflows float arithmetic), got 4.94066e-324")
        else:
            for name in ("image.exr", "error.exr"):
                assert np.isfinite(read_exr(out / name)).all()
            summary = json.loads((out / "summary.json").read_text())
            assert np.isfinite(summary["tolerance"]["predicted_error"])


def test_a_top_up_short_of_the_target_says_so(tmp_path, capsys):
    """The one-round check scales N by at most VerifySettings.max_factor (4): a 1x128 Cornell box
    at relMSE 0.01 (seed 1) measured 4.78x the target, took the 4x, and said only 'predicted
    image_relmse 0.009145 ... (measured error 4.78x the target, 2622 samples added)', as if the
    target were met (an extreme-input sweep, session 35). Now a note on stderr gives the error to
    expect, and the summary keeps the measured factor."""
    doc = example_doc("cornell")
    doc["camera"]["width"], doc["camera"]["height"] = 1, 128
    scene = tmp_path / "thin.json"
    scene.write_text(json.dumps(doc))
    out = tmp_path / "out"
    assert main(["render", str(scene), "--tolerance", "0.01", "--mode", "image_relmse", "--seed", "1",
                 "--no-progress", "-o", str(out)]) == 0
    captured = capsys.readouterr()
    v = json.loads((out / "summary.json").read_text())["verify"]
    assert v["factor"] > 4 and 0 < v["extra_camera_samples"] <= 3 * v["first_round_camera_samples"]
    assert f"note: the verification round measured the error {v['factor']:.3g}x the target and scales the " \
           f"samples by at most 4x: expect about {v['factor'] / 4:.2g}x the target" in captured.err.splitlines()
    assert "note" not in captured.out
