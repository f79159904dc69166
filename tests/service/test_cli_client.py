"""The command-line client against a real farm: the API (uvicorn, API token required) on the
session's redis-server and a worker process; `tolfarm submit/jobs/status/cancel/fetch` run as the
user runs them (service.cli.main), scenes in every accepted form, meshes read beside the scene.
Also the API's scene forms (SceneUpload, JobSpec.format/meshes) and their 4xx naming the place."""
from __future__ import annotations

import base64
import json
import re
import shutil
import subprocess
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import PYTHON, ThreadServer, api_settings, child_env, free_port, reference_image, small_scene, stop

from renderer.meshes import inline_mesh_files
from service import images
from service.cli import CliError, duration, main

DATA = Path(__file__).parents[1] / "data"
ROOT = Path(__file__).parents[2]
TOKEN = "cli-test-token-0123456789"
QUAD_OBJ = b"v -0.5 -0.2 0\nv 0.5 -0.2 0\nv 0.5 0.8 0\nv -0.5 0.8 0\nf 1 2 3 4\n"


@pytest.fixture
def farm_api(redis_url, r):
    """An API that needs TOKEN, with a 1000-spp cap, on the flushed session Redis; yields its URL."""
    from service.app import create_app

    settings = api_settings(redis_url, api_tokens=f"tester:{TOKEN}", max_spp=1000)
    with ThreadServer(create_app(settings)) as srv:
        yield srv.url


@pytest.fixture
def worker(redis_url, farm_api):
    proc = subprocess.Popen([PYTHON, "-m", "service", "worker", "--redis", redis_url, "--concurrency", "1"],
                            env=child_env(), stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    yield proc
    stop(proc)


def tolfarm(capsys, *argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def mitsuba_scene_with_obj(folder: Path) -> Path:
    """The Mitsuba Cornell XML plus an OBJ quad (in meshes/ beside it) in front of the back wall."""
    xml = (DATA / "mitsuba_cornell.xml").read_text().replace("</scene>", """
    <shape type="obj"><string name="filename" value="meshes/quad.obj"/>
        <transform name="to_world"><translate z="-0.9"/></transform><ref id="red"/></shape>
</scene>""")
    (folder / "meshes").mkdir()
    (folder / "meshes" / "quad.obj").write_bytes(QUAD_OBJ)
    path = folder / "box.xml"
    path.write_text(xml)
    return path


@pytest.mark.timeout(300)
def test_submit_wait_follows_the_stages_and_downloads_every_output(farm_api, worker, tmp_path, capsys, r):
    scene = mitsuba_scene_with_obj(tmp_path)
    out = tmp_path / "out"
    code, stdout, stderr = tolfarm(capsys, "submit", scene, "-D", "resx=16", "-D", "resy=16", "--tolerance", "0.1",
                                   "--mode", "image_relmse", "--wait", "-o", out, "--server", farm_api,
                                   "--token", TOKEN, "--interval", "0.1")
    assert code == 0, stderr
    assert "submitted" in stdout and "done in" in stdout and "rfilter 'gaussian'" in stderr  # a warning: stderr
    assert "pilot" in stderr and "final" in stderr  # the bar followed both stages
    job_id = stdout.split("job ", 1)[1].split()[0]
    elapsed = httpx.get(f"{farm_api}/v1/jobs/{job_id}", headers={"Authorization": f"Bearer {TOKEN}"}).json()["elapsed"]
    assert f"job {job_id} done in {duration(elapsed)}: " in stdout
    for name in ("image.exr", "image.png", "summary.json", "error.exr", "maps/samples.png", "maps/rays.png",
                 "maps/r1.png"):
        assert (out / name).stat().st_size > 0, name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["state"] == "done" and summary["spec"]["tolerance"]["value"] == 0.1
    assert images.read_exr(out / "image.exr").shape == (16, 16, 3)

    # a native scene with a mesh_file, uniform sampling: exactly the image of a direct render
    doc = json.loads((ROOT / "examples" / "cornell.json").read_text())
    doc["camera"]["width"] = doc["camera"]["height"] = 16
    doc["shapes"].append({"type": "mesh_file", "file": "quad.obj", "material": "red",
                          "transform": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, -0.9]]})
    native = tmp_path / "native.json"
    native.write_text(json.dumps(doc))
    shutil.copy(tmp_path / "meshes" / "quad.obj", tmp_path / "quad.obj")
    code, stdout, stderr = tolfarm(capsys, "submit", native, "--spp", "6", "--seed", "3", "--wait", "-o",
                                   tmp_path / "u", "--server", farm_api, "--token", TOKEN, "--no-progress")
    assert code == 0, stderr
    ref = reference_image(inline_mesh_files(doc, {"quad.obj": QUAD_OBJ}), 6, 4, 3)
    assert np.array_equal(images.read_exr(tmp_path / "u" / "image.exr"), ref.astype(np.float32))

    # jobs (server and token from the environment), status, fetch
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TOLFARM_SERVER", farm_api)
        mp.setenv("TOLFARM_TOKEN", TOKEN)
        code, stdout, _ = tolfarm(capsys, "jobs")
    assert code == 0 and job_id in stdout and "2 of 2 jobs" in stdout
    code, stdout, _ = tolfarm(capsys, "status", job_id, "--server", farm_api, "--token", TOKEN)
    assert code == 0 and f"job {job_id}: done" in stdout and "tolerance image_relmse 0.1" in stdout
    code, stdout, _ = tolfarm(capsys, "fetch", job_id, "-o", tmp_path / "again", "--server", farm_api, "--token", TOKEN)
    assert code == 0
    assert (tmp_path / "again" / "image.exr").read_bytes() == (out / "image.exr").read_bytes()
    code, stdout, _ = tolfarm(capsys, "workers", "--server", farm_api, "--token", TOKEN)
    (row,) = [line for line in stdout.splitlines() if f":{worker.pid}:" in line.split()[0]]  # host:pid:suffix
    assert code == 0 and row.split()[1] == "idle" and "1 workers, 1 live" in stdout
    code, stdout, _ = tolfarm(capsys, "workers", "--json", "--server", farm_api, "--token", TOKEN)
    (w,) = json.loads(stdout)
    assert code == 0 and w["pid"] == worker.pid and w["tiles_done"] > 0


@pytest.mark.timeout(300)
def test_submit_wait_of_a_job_that_fails_ends_on_its_own_figures(redis_url, r, tmp_path, capsys):
    """A job that fails (here at scheduling: the plan is over the farm's ray cap) ends the bar on
    its last status's figures: the bar had kept the poll before, 'failed: 0task [..., queued,
    0.00 Mrays]', for a job whose pilot had done all its tasks and 18k rays."""
    from service.app import create_app

    scene = tmp_path / "box.json"
    scene.write_text(json.dumps(small_scene(16, 16)))
    with ThreadServer(create_app(api_settings(redis_url, max_rays=30000))) as srv:
        proc = subprocess.Popen([PYTHON, "-m", "service", "worker", "--redis", redis_url, "--concurrency", "1"],
                                env=child_env(), stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
        try:
            code, stdout, stderr = tolfarm(capsys, "submit", scene, "--tolerance", "0.001", "--mode", "image_relmse",
                                           "--wait", "-o", tmp_path / "out", "--server", srv.url, "--interval", "0.1")
        finally:
            stop(proc)
        job_id = stdout.split("job ", 1)[1].split()[0]
        st = httpx.get(f"{srv.url}/v1/jobs/{job_id}").json()
    assert code == 2 and st["state"] == "failed" and st["stage"] == "scheduling", stderr
    assert stderr.rstrip().endswith(f"job {job_id} failed in stage scheduling: {st['error']}")
    pilot = st["progress"]["pilot"]
    assert pilot["rays_done"] > 0
    last_bar = [line for line in re.split(r"[\r\n]", stderr) if line.startswith("failed")][-1]
    assert f"{pilot['tasks_done']}/{pilot['tasks_total']}" in last_bar, last_bar
    assert f"{pilot['rays_done'] / 1e6:.2f}/{pilot['rays_predicted'] / 1e6:.2f} Mrays" in last_bar, last_bar
    assert "queued" not in last_bar


def test_cancel_and_fetch_of_an_unfinished_job(farm_api, tmp_path, capsys, r):
    """No worker: the job stays queued, so fetch refuses, and cancel ends it."""
    code, stdout, stderr = tolfarm(capsys, "submit", ROOT / "examples" / "cornell.json", "--spp", "64",
                                   "--server", farm_api, "--token", TOKEN)
    assert code == 0, stderr
    job_id = stdout.split("job ", 1)[1].split()[0]
    code, _, stderr = tolfarm(capsys, "fetch", job_id, "--server", farm_api, "--token", TOKEN)
    assert code == 2 and "is still queued" in stderr and len(stderr.splitlines()) == 1
    code, stdout, _ = tolfarm(capsys, "cancel", job_id, "--server", farm_api, "--token", TOKEN)
    assert code == 0 and stdout.strip() == f"job {job_id}: cancelled"
    code, _, stderr = tolfarm(capsys, "cancel", job_id, "--server", farm_api, "--token", TOKEN)
    assert code == 2 and "HTTP 409" in stderr and "cancelled" in stderr
    code, _, stderr = tolfarm(capsys, "fetch", job_id, "--server", farm_api, "--token", TOKEN)
    assert code == 2 and f"job {job_id} cancelled" in stderr


def test_short_durations_are_not_rounded_to_zero(farm_api, capsys, r):
    """A job of 12 ms read 'ELAPSED 0.0 s' in tolfarm jobs (and 'done in 0.0 s' at the end of
    submit --wait): one decimal of a second hid anything under 0.05 s. The cancelled job's
    'finished' (the field worker/lua.py sets) is put 12.3 ms after its 'created'."""
    from service import keys

    code, stdout, stderr = tolfarm(capsys, "submit", ROOT / "examples" / "cornell.json", "--spp", "4",
                                   "--server", farm_api, "--token", TOKEN)
    assert code == 0, stderr
    job_id = stdout.split("job ", 1)[1].split()[0]
    assert tolfarm(capsys, "cancel", job_id, "--server", farm_api, "--token", TOKEN)[0] == 0
    created = float(r.hget(keys.job(job_id), "created"))
    r.hset(keys.job(job_id), "finished", repr(created + 0.0123))
    code, stdout, _ = tolfarm(capsys, "jobs", "--server", farm_api, "--token", TOKEN)
    (row,) = [line for line in stdout.splitlines() if line.startswith(job_id)]
    assert code == 0 and row.split()[1] == "cancelled" and row.endswith("  12 ms"), row
    code, stdout, _ = tolfarm(capsys, "status", job_id, "--server", farm_api, "--token", TOKEN)
    assert code == 0 and "  elapsed: 12 ms\n" in stdout
    assert [duration(s) for s in (0.0, 0.00031, 0.0042, 0.0099, 0.38, 0.9996, 1.25, 75.0)] == [
        "0.00 ms", "0.31 ms", "4.2 ms", "9.9 ms", "380 ms", "1.0 s", "1.2 s", "75.0 s"]


def test_jobs_and_status_show_each_jobs_priority(farm_api, capsys, r):
    """Workers take the highest priority first, but tolfarm jobs and status did not say a job's:
    a job left queued behind another token's could not be told from one of the same priority
    without --json. No worker: both jobs stay queued."""
    ids = {}
    for priority in ("2", "8"):
        code, stdout, stderr = tolfarm(capsys, "submit", ROOT / "examples" / "cornell.json", "--spp", "4",
                                       "--priority", priority, "--server", farm_api, "--token", TOKEN)
        assert code == 0, stderr
        ids[priority] = stdout.split("job ", 1)[1].split()[0]
    code, stdout, _ = tolfarm(capsys, "jobs", "--server", farm_api, "--token", TOKEN)
    header, *rows = stdout.splitlines()
    assert code == 0 and header.split()[:3] == ["ID", "STATE", "PRIORITY"]
    assert {row.split()[0]: row.split()[2] for row in rows[:2]} == {ids["2"]: "2", ids["8"]: "8"}
    code, stdout, _ = tolfarm(capsys, "status", ids["8"], "--server", farm_api, "--token", TOKEN)
    assert code == 0 and stdout.splitlines()[0].endswith(", 256x256, priority 8"), stdout


def test_fetch_of_a_job_being_rendered_names_its_stage(farm_api, capsys, r):
    """A job past its pilot: fetch said 'job ... is still final', the state read as a stage. The
    job is left where a scheduling commit leaves it (worker/lua.py: state and stage 'final'),
    without a worker, so it stays there while fetch asks."""
    from service import keys

    code, stdout, stderr = tolfarm(capsys, "submit", ROOT / "examples" / "cornell.json", "--spp", "4",
                                   "--server", farm_api, "--token", TOKEN)
    assert code == 0, stderr
    job_id = stdout.split("job ", 1)[1].split()[0]
    r.hset(keys.job(job_id), mapping={"state": keys.FINAL, "stage": keys.FINAL})
    code, stdout, stderr = tolfarm(capsys, "fetch", job_id, "--server", farm_api, "--token", TOKEN)
    assert code == 2 and stdout == "" and stderr.strip() == (
        f"tolfarm fetch: error: job {job_id} is still rendering (stage: final); try again when it is done "
        f"(tolfarm status {job_id} shows its progress, tolfarm submit --wait follows a job)")
    code, stdout, _ = tolfarm(capsys, "status", job_id, "--server", farm_api, "--token", TOKEN)
    assert code == 0 and stdout.startswith(f"job {job_id}: final (final 0/")  # the same names


def test_errors_are_one_line_with_a_non_zero_exit(farm_api, tmp_path, capsys, r):
    scene = ROOT / "examples" / "cornell.json"
    cases = [
        (["jobs", "--server", f"http://127.0.0.1:{free_port()}"], "cannot reach the tolfarm server"),
        (["jobs", "--server", "ftp://x"], "error: --server: 'ftp://x' is not an http:// or https:// URL"),
        (["jobs", "--server", farm_api], "HTTP 401"),
        (["status", "f" * 32, "--server", farm_api, "--token", TOKEN], "HTTP 404"),
        (["submit", scene, "--spp", "2000", "--server", farm_api, "--token", TOKEN],
         "HTTP 422: body.spp: 2000 samples per pixel exceed the farm's limit of 1000"),
        (["submit", tmp_path / "none.xml", "--spp", "4", "--server", farm_api], "does not exist"),
    ]
    sphere = tmp_path / "sphere.xml"
    sphere.write_text((DATA / "mitsuba_cornell.xml").read_text().replace('type="cube" id="small-box"', 'type="sphere"'))
    cases.append((["submit", sphere, "--spp", "4", "--server", farm_api],
                  "line 92: the shape plugin 'sphere' is not supported"))
    missing = tmp_path / "missing.xml"
    missing.write_text((DATA / "mitsuba_cornell.xml").read_text().replace(
        "</scene>", '<shape type="ply"><string name="filename" value="gone.ply"/></shape></scene>'))
    cases.append((["render", missing, "--spp", "1", "-o", tmp_path / "x.png"],
                  f"mesh file 'gone.ply' is missing: it was not given with the scene (looked for {tmp_path / 'gone.ply'})"))
    a_file = tmp_path / "a_file"
    a_file.write_text("not a folder")
    (tmp_path / "a_folder.png").mkdir()
    flat = json.loads(scene.read_text())
    for shape in flat["shapes"]:  # every triangle collapsed onto a line: nothing left to render
        shape["vertices"] = [[float(i), 0.0, 0.0] for i in range(len(shape["vertices"]))]
    (tmp_path / "flat.json").write_text(json.dumps(flat))
    cases += [
        (["render", tmp_path, "--spp", "1", "-o", tmp_path / "x.png"], "is a directory, not a file"),
        (["render", scene, "--spp", "1", "-o", a_file / "x.png"], f"cannot create folder {a_file}"),
        (["render", scene, "--tolerance", "0.1", "-o", a_file / "out"], f"cannot create folder {a_file}"),
        (["render", scene, "--spp", "1", "-o", tmp_path / "a_folder.png"], "give the image's file name"),
        (["render", scene, "--spp", "1", "--seed", "-1", "-o", tmp_path / "x.png"], "--seed must be in [0, 2^63)"),
        (["render", scene, "--spp", "1", "--seed", str(2**64), "-o", tmp_path / "x.png"], "--seed must be in"),
        (["render", scene, "--spp", "1", "--pilot-spp", "0", "-o", tmp_path / "x.png"], "--pilot-spp is for --tolerance"),
        (["render", scene, "--tolerance", "0.1", "--pilot-spp", "0", "-o", tmp_path / "o"], "pilot_spp must be >= 2"),
        (["render", tmp_path / "flat.json", "--spp", "1", "-o", tmp_path / "x.png"], "every triangle is degenerate"),
        (["render", DATA / "mitsuba_cornell.xml", "-D", "rexs=32", "--spp", "1", "-o", tmp_path / "x.png"],
         "parameter 'rexs' is not used by the scene (its parameters: "),
        (["submit", tmp_path / "flat.json", "--spp", "4", "--server", farm_api], "every triangle is degenerate"),
        (["submit", scene, "--tolerance", "nan", "--server", farm_api], "--tolerance must be a finite number > 0"),
        (["submit", scene, "--spp", "4", "--mode", "image_relmse", "--server", farm_api], "--mode is for --tolerance jobs"),
        # the API's 422 named its field, 'body.priority', not the flag (until session 35)
        (["submit", scene, "--spp", "4", "--priority", "10", "--server", farm_api, "--token", TOKEN],
         "tolfarm submit: error: --priority must be in [0, 9], got 10"),
        (["submit", scene, "--spp", "4", "--wait", "--interval", "-1", "--server", farm_api, "--token", TOKEN],
         "--interval must be a number of seconds > 0"),
        (["submit", scene, "--spp", "4", "--wait", "--interval", "1e308", "--server", farm_api, "--token", TOKEN],
         "--interval must be a number of seconds > 0 and at most 3600, got 1e+308"),  # a traceback, its job made
        (["submit", scene, "--spp", "4", "--wait", "-o", a_file / "sub", "--server", farm_api, "--token", TOKEN],
         f"cannot create folder {a_file}"),
        (["up", "--workers", "0"], "--workers must be at least 1"),
        (["up", "--port", "70000"], "--port must be in [1, 65535], got 70000"),  # once Redis and a worker had started
        # ids and tokens that are not URL path or header text: tracebacks or misleading until session 33
        (["status", ".", "--server", farm_api, "--token", TOKEN], "'.' is not a job id"),
        (["status", "?", "--server", farm_api, "--token", TOKEN], "'?' is not a job id"),
        (["cancel", "a\nb", "--server", farm_api, "--token", TOKEN], "'a\\nb' is not a job id"),
        (["status", "f" * 32, "--server", farm_api, "--token", "\u00e9t\u00e9"],
         "error: --token: a token is printable ASCII without spaces"),
        (["jobs", "--server", farm_api, "--token", "a\nb"], "error: --token: a token is printable ASCII without spaces"),
    ]
    # a face past the last vertex said trimesh's 'index 8 is out of bounds for axis 0 with size 3',
    # and a mesh path that is a folder did not say which shape named it (session 35)
    (tmp_path / "bad.obj").write_bytes(b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2 9\n")
    (tmp_path / "folder.obj").mkdir()
    n = len(flat["shapes"])
    for name in ("bad", "folder"):
        doc = json.loads(scene.read_text())
        doc["shapes"].append({"type": "mesh_file", "file": f"{name}.obj", "material": "white"})
        (tmp_path / f"{name}.json").write_text(json.dumps(doc))
        (tmp_path / f"{name}.xml").write_text((DATA / "mitsuba_cornell.xml").read_text().replace(
            "</scene>", f'<shape type="obj"><string name="filename" value="{name}.obj"/></shape></scene>'))
    face = "mesh file 'bad.obj': face 2 (line 5) refers to vertex 9, but the file has 3 vertices"
    folder = f"mesh file {tmp_path / 'folder.obj'} is a directory, not a file"
    for verb in (["render"], ["submit", "--server", farm_api]):
        extra = ["-o", tmp_path / "x.png"] if verb == ["render"] else []
        cases += [
            ([verb[0], tmp_path / "bad.json", "--spp", "1", *verb[1:], *extra], f"{tmp_path / 'bad.json'}: shapes.{n}: {face}"),
            ([verb[0], tmp_path / "bad.xml", "--spp", "1", *verb[1:], *extra], f"{tmp_path / 'bad.xml'}: line 108: {face}"),
            ([verb[0], tmp_path / "folder.json", "--spp", "1", *verb[1:], *extra],
             f"{tmp_path / 'folder.json'}: shapes.{n}: {folder}"),
            ([verb[0], tmp_path / "folder.xml", "--spp", "1", *verb[1:], *extra], f"{tmp_path / 'folder.xml'}: line 108: {folder}"),
        ]
    for argv, what in cases:
        code, _, stderr = tolfarm(capsys, *argv)
        assert code == 2 and what in stderr and len(stderr.strip().splitlines()) == 1, (argv, stderr)
    assert r.keys("tf:job:*") == []  # the refused submissions made no job


def test_api_takes_mitsuba_scenes_and_meshes_naming_the_place_of_errors(http):
    xml = (DATA / "mitsuba_cornell.xml").read_text()
    d = json.loads((DATA / "mitsuba_cornell.json").read_text())
    resp = http.post("/v1/scenes", json={"format": "mitsuba_dict", "scene": d})
    assert resp.status_code == 201, resp.text
    body = resp.json()
    assert body["triangles"] == 36 and body["width"] == 256 and "rfilter 'gaussian'" in body["warnings"][0]
    # the stored scene is plain tolfarm: inline meshes, no file names
    stored = http.get(body["url"]).json()
    assert [s["type"] for s in stored["shapes"]] == ["mesh"] * 8

    quad = base64.b64encode(QUAD_OBJ).decode()
    native = json.loads((ROOT / "examples" / "cornell.json").read_text())
    past_the_end = base64.b64encode(b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2 9\n").decode()
    with_obj = xml.replace("</scene>", '<shape type="obj"><string name="filename" value="q.obj"/></shape></scene>')
    resp = http.post("/v1/jobs", json={"scene": with_obj, "format": "mitsuba_xml", "meshes": {"q.obj": quad},
                                       "params": {"resx": "16", "resy": "16"}, "spp": 4})
    assert resp.status_code == 201, resp.text
    assert resp.json()["warnings"] and http.get(resp.json()["urls"]["self"]).json()["width"] == 16
    stored_spec = http.get(resp.json()["urls"]["self"]).json()["spec"]
    assert stored_spec["format"] == "tolfarm" and stored_spec["meshes"] is None and stored_spec["scene"] is None

    bad = [
        ({"format": "mitsuba_xml", "scene": xml.replace('type="diffuse" id="red"', 'type="plastic" id="red"')},
         ["body", "scene", "line 41"], "the bsdf plugin 'plastic' is not supported"),
        ({"format": "mitsuba_xml", "scene": with_obj}, ["body", "scene", "line 108"], "'q.obj' is missing"),
        ({"format": "mitsuba_xml", "scene": with_obj, "meshes": {"q.obj": "%%%"}}, ["body", "meshes", "q.obj"],
         "not valid base64"),
        # trimesh's 'index 8 is out of bounds for axis 0 with size 3' until session 35
        ({"format": "mitsuba_xml", "scene": with_obj, "meshes": {"q.obj": past_the_end}}, ["body", "scene", "line 108"],
         "mesh file 'q.obj': face 2 (line 5) refers to vertex 9, but the file has 3 vertices"),
        ({"scene": {**native, "shapes": native["shapes"] + [{"type": "mesh_file", "file": "q.obj", "material": "white"}]},
          "meshes": {"q.obj": past_the_end}}, ["body", "scene", "shapes", str(len(native["shapes"]))],
         "mesh file 'q.obj': face 2 (line 5) refers to vertex 9, but the file has 3 vertices"),
        ({"format": "mitsuba_dict", "scene": {**d, "red": {"type": "plastic"}}}, ["body", "scene", "red"],
         "the bsdf plugin 'plastic'"),
        ({"format": "pbrt", "scene": {}}, ["body", "format"], "Input should be"),
        ({"format": "mitsuba_xml", "scene": xml, "params": {"resxx": "16"}}, ["body", "scene"],
         "parameter 'resxx' is not used by the scene"),  # a typo is not silently ignored
    ]
    for upload, loc, msg in bad:
        resp = http.post("/v1/scenes", json=upload)
        assert resp.status_code == 422, resp.text
        assert any(e["loc"] == loc and msg in e["msg"] for e in resp.json()["detail"]), resp.json()
    resp = http.post("/v1/jobs", json={"scene_id": "0" * 64, "format": "mitsuba_xml", "spp": 4})
    assert resp.status_code == 422 and "describe an inline scene" in resp.text
    for path, body in (("/v1/jobs", {"scene": "{}", "spp": 4}), ("/v1/scenes", {"format": "mitsuba_dict", "scene": xml}),
                       ("/v1/jobs", {"scene": d, "format": "mitsuba_xml", "spp": 4})):
        resp = http.post(path, json=body)
        assert resp.status_code == 422 and "only mitsuba_xml is text" in resp.text, resp.text


def test_a_mesh_file_no_shape_uses_is_refused_naming_it(http, scene_doc):
    """An uploaded mesh that no shape of the scene uses is a 422 at meshes.<name>, as a Mitsuba
    parameter the scene does not declare is: it was accepted without a word (the scene rendered
    without it, e.g. a shape's file renamed on one side only, or the shape left out). The CLI
    sends only the files its scene names, so it cannot send one."""
    quad = base64.b64encode(QUAD_OBJ).decode()
    native = {**scene_doc, "shapes": [*scene_doc["shapes"], {"type": "mesh_file", "file": "quad.obj", "material": "red"}]}
    xml = (DATA / "mitsuba_cornell.xml").read_text().replace(
        "</scene>", '<shape type="obj"><string name="filename" value="q.obj"/></shape></scene>')
    cases = [("/v1/jobs", {"scene": scene_doc, "meshes": {"bunny.ply": quad}, "spp": 4}, "bunny.ply", "none"),
             ("/v1/jobs", {"scene": native, "meshes": {"quad.obj": quad, "Quad.obj": quad}, "spp": 4}, "Quad.obj",
              "'quad.obj'"),
             ("/v1/scenes", {"format": "mitsuba_xml", "scene": xml, "meshes": {"q.obj": quad, "ü.obj": quad}}, "ü.obj",
              "'q.obj'")]
    for path, body, name, uses in cases:
        resp = http.post(path, json=body)
        assert resp.status_code == 422, resp.text
        assert resp.json()["detail"] == [{"loc": ["body", "meshes", name], "type": "unused_mesh", "msg": (
            f"no shape of the scene uses mesh file {name!r} (the files it uses: {uses})")}]
    assert http.post("/v1/jobs", json={"scene": native, "meshes": {"quad.obj": quad}, "spp": 4}).status_code == 201


def test_waiting_rides_out_an_api_outage_and_a_503_then_gives_up_in_bounded_time(capsys):
    """FarmClient.poll (what `submit --wait` and its progress loop read the job with): connection
    refused, then a 503 (Redis restarting), then the answer; each retry said on stderr, the sleeps
    backing off. An API that stays away ends the wait with one error after the retry window. The
    clock and the sleeps are injected (no real waiting); the server is a real HTTP server."""
    import http.server
    import threading

    from service import keys
    from service.cli import CliError
    from service.client.api import FarmClient
    from service.client.settings import ClientSettings

    port = free_port()
    answers = [(503, {"detail": "Redis is unreachable, try again shortly"}), (200, {"state": "final"})]

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            code, body = answers.pop(0)
            data = json.dumps(body).encode()
            self.send_response(code)
            self.send_header("content-type", "application/json")
            self.send_header("content-length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        def log_message(self, *a):
            pass

    servers, now, slept = [], [0.0], []

    def sleep(s):  # the API comes up (binds its port) during the first back-off
        if not slept:
            servers.append(http.server.HTTPServer(("127.0.0.1", port), Handler))
            threading.Thread(target=servers[0].serve_forever, daemon=True).start()
        slept.append(s)
        now[0] += s

    try:
        with FarmClient(ClientSettings(server=f"http://127.0.0.1:{port}")) as c:
            assert c.poll("/v1/jobs/x", sleep=sleep, clock=lambda: now[0]) == {"state": "final"}
    finally:
        for server in servers:
            server.shutdown()
            server.server_close()
    err = capsys.readouterr().err
    assert slept == [keys.CLIENT_BACKOFF_BASE, 2 * keys.CLIENT_BACKOFF_BASE]
    assert err.count("retrying in") == 2 and "cannot reach" in err and "HTTP 503" in err

    now[0], slept[:] = 0.0, [1]  # nothing listens any more: bounded, then one error
    with FarmClient(ClientSettings(server=f"http://127.0.0.1:{port}")) as c:
        with pytest.raises(CliError, match="after retrying for 30 s"):
            c.poll("/v1/jobs/x", retry_s=30, sleep=sleep, clock=lambda: now[0])
    assert 20 <= now[0] <= 30


def test_a_server_that_is_not_a_tolfarm_api_is_one_line(tmp_path, capsys, monkeypatch):
    """--server naming another web server (a real http.server): its JSON of another shape was a
    KeyError or TypeError traceback, its HTML error pages were printed markup and all over several
    lines; and TOLFARM_TIMEOUT=inf an OverflowError traceback from the socket."""
    import http.server
    import threading

    answers = {"/v1/jobs": (200, "application/json", b'{"hello": "world"}'),
               "/v1/workers": (200, "application/json", b"[1, 2]")}

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            if self.path.split("?")[0] not in answers:
                return self.send_error(404)  # its HTML error page
            code, kind, data = answers[self.path.split("?")[0]]
            self.send_response(code)
            self.send_header("content-type", kind)
            self.send_header("content-length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        def log_message(self, *a):
            pass

    server = http.server.HTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{server.server_address[1]}"
    other = f"is {url} a tolfarm API?"
    try:
        for argv, what in ((["jobs"], "GET /v1/jobs: the server's answer has no 'jobs', 'total': " + other),
                           (["workers"], "GET /v1/workers: the server's answer is not a JSON object: " + other),
                           (["status", "f" * 32], "HTTP 404: Not Found (an HTML page, not the API's JSON): " + other),
                           (["fetch", "f" * 32], "HTTP 404: Not Found (an HTML page, not the API's JSON): " + other),
                           (["submit", ROOT / "examples" / "cornell.json", "--spp", "4"], "POST /v1/jobs: HTTP 501: ")):
            code, _, stderr = tolfarm(capsys, *argv, "--server", url)
            assert code == 2 and what in stderr and len(stderr.strip().splitlines()) == 1, (argv, stderr)
    finally:
        server.shutdown()
        server.server_close()
    monkeypatch.setenv("TOLFARM_TIMEOUT", "inf")
    code, _, stderr = tolfarm(capsys, "jobs", "--server", url)
    assert code == 2 and "TOLFARM_TIMEOUT=inf: Input should be less than or equal to 86400" in stderr, stderr


def test_a_utf16_xml_scene_file_reads_as_its_utf8_twin(tmp_path):
    """An XML scene saved as UTF-16 (with its byte-order mark, as editors write it) was refused by
    the CLI as 'not UTF-8 text', while an XML parser, and the API given its text, take it."""
    from service.client.scene_files import read_scene_file

    text = (DATA / "mitsuba_cornell.xml").read_text()
    utf8 = read_scene_file(DATA / "mitsuba_cornell.xml")
    for name, data in (("utf16.xml", text.replace('encoding="utf-8"', 'encoding="utf-16"').encode("utf-16")),
                       ("bom.xml", b"\xef\xbb\xbf" + text.encode())):
        (tmp_path / name).write_bytes(data)
        got = read_scene_file(tmp_path / name)
        assert got.imported.scene == utf8.imported.scene, name
    (tmp_path / "broken.xml").write_bytes(b"\xff\xfe" + b"\x00\xd8")  # a lone surrogate
    with pytest.raises(CliError, match="broken.xml: not UTF-16 text"):
        read_scene_file(tmp_path / "broken.xml")


def test_a_password_in_the_server_url_is_not_repeated_in_messages(capsys):
    """--server https://user:password@host: every message naming the server repeated the password
    (an unreachable server, a server that is not tolfarm, a URL of another scheme)."""
    port = free_port()
    for argv in (["jobs", "--server", f"http://ops:s3cret-pass@127.0.0.1:{port}"],
                 ["status", "f" * 32, "--server", f"http://ops:s3cret-pass@127.0.0.1:{port}"],
                 ["jobs", "--server", f"ftp://ops:s3cret-pass@127.0.0.1:{port}"]):
        code, out, stderr = tolfarm(capsys, *argv)
        assert code == 2 and "s3cret-pass" not in stderr + out, stderr
        assert "ops:***@" in stderr, stderr


def test_submit_warns_on_stderr(farm_api, tmp_path, capsys):
    """The import's warnings (a Gaussian rfilter replaced) on stderr; stdout the job's line alone,
    as a script reading the id from it expects."""
    code, out, err = tolfarm(capsys, "submit", DATA / "mitsuba_cornell.xml", "-D", "resx=4", "-D", "resy=4",
                             "--spp", "1", "--server", farm_api, "--token", TOKEN)
    assert code == 0 and err.startswith("warning: line 26: rfilter 'gaussian' (line 29) replaced by a box filter")
    assert out.startswith("job ") and " submitted (" in out and len(out.splitlines()) == 1


@pytest.mark.parametrize("env, said", [
    ({"TOLFARM_SERVER": "ftp://x"}, "TOLFARM_SERVER: 'ftp://x' is not an http:// or https:// URL"),
    ({"TOLFARM_TOKEN": "s3cret token"}, "TOLFARM_TOKEN: a token is printable ASCII without spaces"),
    ({"TOLFARM_TIMEOUT": "0"}, "TOLFARM_TIMEOUT=0: Input should be greater than 0"),
])
def test_a_bad_client_variable_is_named_as_the_variable(env, said, monkeypatch, capsys):
    """'server: ...' named neither the flag nor the variable (the farm's own settings name theirs)."""
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    code, _, stderr = tolfarm(capsys, "jobs")
    assert code == 2 and stderr == f"tolfarm jobs: error: {said}\n" and "s3cret" not in stderr
