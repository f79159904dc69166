"""The dashboard in a real headless Chromium (Debian's `chromium`, driven by Playwright; no browser
download): a real redis-server, the API and a worker as `tolfarm` processes, jobs submitted over
HTTP from the test. The page shows the queued job, its progress, then the final image (checked
pixel for pixel against GET image.png), the error and rate maps; its cancel and retry buttons
change jobs through the API. Screenshots are saved under the test's tmp dir."""
from __future__ import annotations

import base64
import io
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from PIL import Image
from conftest import PYTHON, ThreadServer, api_settings, child_env, small_scene, stop, wait_for

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
SIZE = 48  # pixels a side: 36 pilot tiles of 8 x 8, so that a fast machine still shows progress
# relMSE 2e-4: ~15 M final rays in tasks of 50 000, a few seconds on one worker, so the page
# (refreshing every 200 ms) sees a stage part done; at 1e-2 the final stage was 16 tasks and ~60 ms,
# and at 1e-3 (~3 M rays, ~0.3 s once a task became one numba call) one CI run of three saw the
# whole job pass between two of the page's updates on a loaded machine
TOLERANCE_JOB = {"tolerance": {"mode": "image_relmse", "value": 2e-4}, "seed": 3,
                 "pilot": {"spp": 8, "rates": [3, 2, 2]}, "tile_size": 8, "task_rays": 50_000}

needs_chromium = pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=(
    f"{CHROMIUM} is missing (.ci/run installs Debian's chromium package; apt-get install -y chromium)"))


TOKEN = "dashboard-test-token-0123456789"


@pytest.fixture(scope="module")
def worker(redis_url):
    """start() runs one `tolfarm worker` process for the module (started by the first test that
    needs it, at the moment it chooses); stopped at the end."""
    procs = []

    def start():
        if not procs:
            procs.append(subprocess.Popen([PYTHON, "-m", "service", "worker", "--redis", redis_url,
                                           "--concurrency", "1"], env=child_env(),
                                          stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT))

    yield start
    for p in procs:
        stop(p)


@pytest.fixture
def api(redis_url, r):
    """The API under uvicorn on the session's (flushed) Redis, requiring a bearer token."""
    from service.app import create_app

    with ThreadServer(create_app(api_settings(redis_url, api_tokens=f"dash:{TOKEN}"))) as srv:
        yield srv.url


@pytest.fixture
def client(api):
    with httpx.Client(base_url=api, timeout=30, headers={"Authorization": f"Bearer {TOKEN}"}) as c:
        yield c


@pytest.fixture
def browser():
    """A Chromium page in a fresh profile (its own user-data-dir, removed afterwards)."""
    from playwright.sync_api import sync_playwright

    profile = tempfile.mkdtemp(prefix="tolfarm-chromium-")
    with sync_playwright() as pw:
        context = pw.chromium.launch_persistent_context(profile, executable_path=CHROMIUM,
                                                        headless=True, args=ARGS,
                                                        viewport={"width": 1280, "height": 900})
        try:
            page = context.new_page()
            page.set_default_timeout(30_000)
            yield page
        finally:
            context.close()
            shutil.rmtree(profile, ignore_errors=True)


def snapshot(page) -> dict:
    """What the job page shows now: state, each stage's progress bar, the preview's caption."""
    return page.evaluate("""() => ({
        state: document.querySelector('#job-state').textContent,
        bars: [...document.querySelectorAll('#stages progress')].map(b => [b.value, b.max]),
        preview: document.querySelector('#preview-note').textContent,
        eta: document.querySelector('#stages .eta') && document.querySelector('#stages .eta').textContent})""")


@needs_chromium
@pytest.mark.timeout(300)
def test_dashboard_follows_a_job_to_its_final_image(api, client, worker, browser, tmp_path):
    page, c = browser, client
    page.goto(api + "/?refresh=200")
    # the API wants a token: the page says so, and works once one is saved (kept in localStorage)
    page.wait_for_selector("#notice:has-text('enter an API token')")
    page.fill("#token", TOKEN)
    page.click("#token-form button")
    page.wait_for_selector("#jobs-empty:not([hidden])")
    assert page.evaluate("() => localStorage.getItem('tolfarm.token')") == TOKEN
    doc = small_scene(SIZE, SIZE)
    resp = c.post("/v1/jobs", json={"scene": doc, **TOLERANCE_JOB})
    assert resp.status_code == 201, resp.text
    job_id = resp.json()["id"]
    row = page.wait_for_selector(f'tr[data-job="{job_id}"]')
    assert "queued" in row.inner_text() and "0 / 36 tasks" in row.inner_text()

    page.click(f'tr[data-job="{job_id}"] a')
    page.wait_for_function("s => document.querySelector('#job-state').textContent === s", arg="queued")
    worker()  # only now: the page must see the job go through its stages
    seen, deadline = [], time.monotonic() + 180
    while time.monotonic() < deadline:
        seen.append(snapshot(page))
        if seen[-1]["state"] in ("done", "failed", "cancelled"):
            break
        running = tmp_path / "dashboard_job_running.png"
        if seen[-1]["preview"] == "(preview, refreshing)" and not running.exists():
            page.screenshot(path=str(running))
        time.sleep(0.05)
    states = [s["state"] for s in seen]
    assert states[-1] == "done", seen[-5:]
    assert states[0] == "queued" and {"pilot", "final"} & set(states), sorted(set(states))
    # progress shown on the way: some bar partly filled while the job ran
    partial = [s for s in seen if s["state"] not in ("queued", "done")
               and any(0 < v < m for v, m in s["bars"])]
    assert partial, seen
    assert any(s["preview"] == "(preview, refreshing)" for s in seen)  # the image while it rendered

    # the final image: the element shows exactly the API's PNG, at the job's size
    page.wait_for_function("() => document.querySelector('#preview-note').textContent === '(final)'")
    page.wait_for_function("() => document.querySelector('#preview').complete "
                           "&& document.querySelector('#preview').naturalWidth > 0")
    size = page.evaluate("() => [document.querySelector('#preview').naturalWidth, "
                         "document.querySelector('#preview').naturalHeight]")
    assert size == [SIZE, SIZE]
    shown = page.evaluate("""() => { const img = document.querySelector('#preview');
        const c = document.createElement('canvas'); c.width = img.naturalWidth; c.height = img.naturalHeight;
        const ctx = c.getContext('2d'); ctx.drawImage(img, 0, 0);
        return btoa(String.fromCharCode(...ctx.getImageData(0, 0, c.width, c.height).data)); }""")
    png = Image.open(io.BytesIO(c.get(f"/v1/jobs/{job_id}/image.png").content)).convert("RGBA")
    assert np.array_equal(np.frombuffer(base64.b64decode(shown), np.uint8).reshape(SIZE, SIZE, 4), np.asarray(png))
    # every stage's bar full, ETA gone
    final = snapshot(page)
    assert all(v == m > 0 for v, m in final["bars"]) and final["eta"] == "–"

    # error map decoded from error.exr onto a canvas; rate maps r1.. of the plan, side by side
    page.wait_for_selector("#error-map")
    page.wait_for_function("() => document.querySelector('#error-range').textContent !== ''")
    lit = page.evaluate("""() => { const c = document.querySelector('#error-map');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let n = 0; for (let i = 0; i < d.length; i += 4) n += (d[i] + d[i + 1] + d[i + 2]) > 0;
        return [c.width, c.height, n]; }""")
    assert lit[:2] == [SIZE, SIZE] and lit[2] > 0.9 * SIZE * SIZE  # every pixel has a predicted error
    levels = c.get(f"/v1/jobs/{job_id}/summary.json").json()["levels"]
    page.wait_for_function("n => document.querySelectorAll('#maps img.map').length === n", arg=levels + 1)
    widths = page.evaluate("() => [...document.querySelectorAll('#maps img.map')]"
                           ".map(i => [i.dataset.map, i.naturalWidth])")
    assert widths == [["samples", SIZE]] + [[f"r{i}", SIZE] for i in range(1, levels + 1)]
    rays = page.text_content('dd[data-key="rays"]')
    status = c.get(f"/v1/jobs/{job_id}").json()
    total = status["progress"]["pilot"]["rays_done"] + status["progress"]["final"]["rays_done"]
    assert f"{total:,}" in rays
    assert page.is_disabled("#cancel") and page.is_disabled("#retry")
    with page.expect_download() as download:  # fetched with the token, saved as <id>.exr
        page.click("#download-exr")
    assert download.value.suggested_filename == f"{job_id}.exr"
    assert Path(download.value.path()).read_bytes() == c.get(f"/v1/jobs/{job_id}/image.exr").content
    shot = tmp_path / "dashboard_job_done.png"
    page.screenshot(path=str(shot), full_page=True)
    assert shot.stat().st_size > 10_000

    # the farm view: the job done, the worker with a fresh heartbeat
    page.click("text=← all jobs")
    row = page.wait_for_selector(f'tr[data-job="{job_id}"] td.state.done')
    worker = page.wait_for_selector("#workers tbody tr")
    assert worker.query_selector("td.state").inner_text() in ("idle", "busy")
    age = float(worker.query_selector("td.heartbeat").inner_text().split()[0])
    assert 0 <= age < 10
    page.screenshot(path=str(tmp_path / "dashboard_farm.png"), full_page=True)


@needs_chromium
@pytest.mark.timeout(300)
def test_dashboard_cancel_and_retry_buttons(api, client, worker, browser):
    page, c = browser, client
    doc = small_scene(32, 32)
    page.goto(api + "/")
    page.evaluate("t => localStorage.setItem('tolfarm.token', t)", TOKEN)
    # retry: a tolerance job whose plan is over its ray limit (32 x 32 x 8 = 8192 pilot camera rays
    # pass) fails at scheduling; Retry re-runs that stage
    failing = c.post("/v1/jobs", json={"scene": doc, **TOLERANCE_JOB, "limits": {"max_rays": 9000}}).json()
    worker()
    page.goto(api + f"/?refresh=200#/jobs/{failing['id']}")
    page.wait_for_function("() => ['done', 'failed'].includes(document.querySelector('#job-state').textContent)",
                           timeout=120_000)
    assert page.text_content("#job-state") == "failed", c.get(failing["urls"]["self"]).json()
    assert "max_rays = 9000" in page.text_content("#job-error")
    assert page.is_enabled("#retry") and page.is_disabled("#cancel")
    with page.expect_response(lambda r: r.url.endswith(f"/v1/jobs/{failing['id']}/retry")) as retried:
        page.click("#retry")
    assert retried.value.status == 200 and retried.value.json()["state"] == "scheduling"
    wait_for(lambda: c.get(failing["urls"]["self"]).json()["state"] == "failed", 60,
             what="the retried job to fail again at scheduling")

    # cancel: a long job, while the worker renders it
    busy = c.post("/v1/jobs", json={"scene": doc, "spp": 4096, "pilot": {"spp": 2}, "tile_size": 32}).json()
    page.goto(api + f"/?refresh=200#/jobs/{busy['id']}")
    page.wait_for_function("() => ['pilot', 'final'].includes(document.querySelector('#job-state').textContent)",
                           timeout=120_000)
    with page.expect_response(lambda r: r.url.endswith(f"/v1/jobs/{busy['id']}")
                              and r.request.method == "DELETE") as cancelled:
        page.click("#cancel")
    assert cancelled.value.status == 200
    page.wait_for_function("() => document.querySelector('#job-state').textContent === 'cancelled'")
    assert c.get(busy["urls"]["self"]).json()["state"] == "cancelled"
    assert "is now cancelled" in page.text_content("#notice")


def test_dashboard_files_need_no_token_and_are_the_only_files_served(api):
    """The page and its scripts hold no data, so they are served without a token (the data behind
    them, /v1 and /metrics, needs one); nothing but the shipped files can be named."""
    for path, kind in (("/", "text/html"), ("/dashboard/dashboard.js", "text/javascript"),
                       ("/dashboard/exr.js", "text/javascript"), ("/dashboard/dashboard.css", "text/css")):
        resp = httpx.get(api + path)
        assert resp.status_code == 200 and resp.headers["content-type"].startswith(kind), path
    assert "/dashboard/dashboard.js" in httpx.get(api + "/").text
    for path in ("/dashboard/..%2Fapp.py", "/dashboard/nope.js", "/dashboard/.hidden.js",
                 "/dashboard/index.py", "/dashboard/" + "a" * 300 + ".js"):  # the last: a 500 (ENAMETOOLONG) until session 33
        assert httpx.get(api + path).status_code == 404, path
    assert httpx.get(api + "/v1/jobs").status_code == 401
    assert httpx.get(api + "/metrics").status_code == 401
    assert httpx.get(api + "/metrics", headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200


@needs_chromium
@pytest.mark.timeout(120)
def test_dashboard_stage_times_under_a_second_read_as_the_apis_not_zero(api, client, browser, redis_url):
    """A stage of a few ms read 'time: pilot 0.0 s' (one decimal of seconds); below a second the
    page says ms, as the CLI does (service.cli.duration), to the summary's figure."""
    from service.cli import duration
    from service.redis_conn import connect
    from worker.loop import Worker

    job = client.post("/v1/jobs", json={"scene": small_scene(16, 16), "spp": 4, "tile_size": 16}).json()["id"]
    r = connect(redis_url)
    try:
        Worker(r, block_ms=50).run(idle_exit=0.5)
    finally:
        r.close()
    seconds = client.get(f"/v1/jobs/{job}/summary.json").json()["seconds"]
    assert 0 < seconds["pilot"] < 0.9995, seconds  # a 16 x 16 tile at 4 spp
    page = browser
    page.goto(api + "/")
    page.evaluate("t => localStorage.setItem('tolfarm.token', t)", TOKEN)
    page.goto(api + f"/?refresh=200#/jobs/{job}")
    page.wait_for_selector('#summary dd[data-key="time: pilot"]')
    for stage in ("pilot", "total"):
        shown = page.text_content(f'#summary dd[data-key="time: {stage}"]')
        assert shown == duration(seconds[stage]), (stage, shown, seconds[stage])
    assert page.evaluate("() => [duration(0.0042), duration(0.038), duration(0.00031), duration(2.5)]") == [
        "4.2 ms", "38 ms", "0.31 ms", "2.5 s"]


@needs_chromium
@pytest.mark.timeout(120)
def test_dashboard_says_when_the_farm_has_more_jobs_than_it_lists(api, client, browser):
    """The farm view asks for the newest 100 jobs: with more, the table looked like all of them."""
    sid = client.post("/v1/scenes", json=small_scene(8, 8)).json()["id"]
    page = browser
    page.goto(api + "/")
    page.evaluate("t => localStorage.setItem('tolfarm.token', t)", TOKEN)
    page.goto(api + "/?refresh=200")
    page.wait_for_selector("#jobs-empty:not([hidden])")
    assert page.is_hidden("#jobs-cut")
    for n in range(101):  # finished at once: unfinished, they would meet the in-flight limit of 100
        job = client.post("/v1/jobs", json={"scene_id": sid, "spp": 1, "pilot": {"spp": 1}})
        assert job.status_code == 201, job.text
        # 409: the module's worker, when an earlier test started it, rendered the job first
        assert client.delete(f"/v1/jobs/{job.json()['id']}").status_code in (200, 409)
        if n == 99:
            page.wait_for_function("() => document.querySelectorAll('#jobs tbody tr').length === 100")
            assert page.is_hidden("#jobs-cut")  # all of them shown: nothing to say
    total = client.get("/v1/jobs", params={"limit": 1}).json()["total"]
    assert total == 101
    page.wait_for_selector("#jobs-cut:not([hidden])")
    assert page.text_content("#jobs-cut") == "showing the newest 100 of 101 jobs"
    assert page.eval_on_selector_all("#jobs tbody tr", "rows => rows.length") == 100
