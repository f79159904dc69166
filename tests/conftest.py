"""Shared fixtures: a REAL redis-server per test session (no fakes anywhere), flushed per test.

`redis_url` starts `redis-server --port N --save '' --appendonly no` in a temporary directory on a
free port, waits for PING, yields redis://127.0.0.1:N/0 and kills the server at the end.
"""
from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"


def example_doc(name: str, size: int | None = None) -> dict:
    """examples/<name>.json as a dict, its camera resized to size x size pixels when given."""
    doc = json.loads((EXAMPLES / f"{name}.json").read_text())
    if size is not None:
        doc["camera"]["width"] = doc["camera"]["height"] = size
    return doc


def example_scene(name: str, size: int | None = None):
    """The compiled scene of example_doc(name, size)."""
    from renderer.geometry import compile_scene  # numba and Embree: only for tests that render
    from renderer.scene import load_scene

    return compile_scene(load_scene(example_doc(name, size)))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_redis(workdir: Path, port: int, *extra: str, password: str | None = None,
                **client_kw: object) -> subprocess.Popen:
    """Start redis-server on 127.0.0.1:port in workdir (with requirepass if a password is given);
    wait (<= 10 s) until it answers PING (asked with redis.Redis(**client_kw), e.g. ssl=True)."""
    exe = shutil.which("redis-server")
    if exe is None:
        pytest.fail("redis-server is not on PATH: the service tests need a real Redis 7 "
                    "(apt-get install redis-server)", pytrace=False)
    proc = subprocess.Popen(
        [exe, "--port", str(port), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no",
         "--dir", str(workdir), *(("--requirepass", password) if password else ()), *extra],
        stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    import redis

    client = redis.Redis(port=port, password=password, socket_connect_timeout=0.2, **client_kw)
    deadline = time.monotonic() + 10
    while True:
        try:
            client.ping()
            return proc
        except redis.ConnectionError:
            if proc.poll() is not None or time.monotonic() > deadline:
                proc.kill()
                pytest.fail(f"redis-server did not start on port {port}", pytrace=False)
            time.sleep(0.05)
        finally:
            client.close()


def stop(proc: subprocess.Popen, timeout: float = 10) -> None:
    """Terminate a child process (SIGTERM, then SIGKILL after timeout)."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


@pytest.fixture(scope="session")
def redis_url(tmp_path_factory):
    port = free_port()
    proc = start_redis(tmp_path_factory.mktemp("redis"), port)
    yield f"redis://127.0.0.1:{port}/0"
    proc.kill()
    proc.wait(5)


@pytest.fixture
def r(redis_url):
    """A client on the session's Redis, flushed before each test."""
    from service.redis_conn import connect

    client = connect(redis_url)
    client.flushall()
    yield client
    client.close()


def child_env() -> dict[str, str]:
    """Environment for farm processes started by tests: the repository on PYTHONPATH."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


PYTHON = sys.executable


class ThreadServer:
    """uvicorn serving an app in a thread of the test process, on a free loopback port."""

    def __init__(self, app):
        import uvicorn

        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=self.port,
                                                    log_level="warning", lifespan="on"))
        import threading

        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self):
        self.thread.start()
        deadline = time.monotonic() + 20
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                pytest.fail("uvicorn did not start", pytrace=False)
            time.sleep(0.02)
        return self

    def __exit__(self, *exc):
        self.server.should_exit = True
        self.thread.join(10)


def api_settings(redis_url: str, **overrides):
    from service.settings import Settings

    return Settings(redis_url=redis_url, **overrides)


@pytest.fixture(scope="session")
def api(redis_url):
    """The API (uvicorn, in a thread) on the session's Redis; yields its base URL."""
    from service.app import create_app

    with ThreadServer(create_app(api_settings(redis_url, max_body_bytes=1 << 20))) as srv:
        yield srv.url


@pytest.fixture
def http(api, r):
    """An httpx client on the API; Redis flushed first (via `r`)."""
    import httpx

    with httpx.Client(base_url=api, timeout=30) as client:
        yield client


def wait_for(predicate, timeout: float, interval: float = 0.1, what: str = "condition"):
    """Poll predicate() until it returns a truthy value (returned) or timeout seconds pass."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}", pytrace=False)
        time.sleep(interval)


# --- a small scene and its in-process reference render ----------------------------------------------


def small_scene(width: int = 32, height: int = 32) -> dict:
    """The example Cornell box at a tiny resolution (same camera, fewer pixels)."""
    scene = json.loads((ROOT / "examples" / "cornell.json").read_text())
    scene["camera"]["width"], scene["camera"]["height"] = width, height
    return scene


def reference_image(scene_doc: dict, spp: int, pilot_spp: int, seed: int) -> np.ndarray:
    """What the farm must produce bit for bit for a uniform job: all pixels' pilot samples
    [0, pilot_spp) (pilot stream, pilot statistics on) merged first, then the final samples
    [0, spp - pilot_spp) (final stream), each rendered by one direct render_task call."""
    from renderer.accum import SampleSums
    from renderer.geometry import compile_scene
    from renderer.scene import load_scene
    from renderer.tracer import STREAM_FINAL, STREAM_PILOT, TraceSettings, render_task

    scene = load_scene(scene_doc)
    cs = compile_scene(scene)
    w, h = scene.camera.width, scene.camera.height
    pix = np.arange(w * h, dtype=np.int64)
    zeros = np.zeros_like(pix)
    settings = TraceSettings(max_depth=scene.max_depth)
    sums = SampleSums.zeros(w * h)
    pilot = render_task(cs, pix, zeros, np.full_like(pix, pilot_spp), None, seed, STREAM_PILOT,
                        settings, pilot=True)
    sums.merge_into(pix, pilot.sums)
    if spp > pilot_spp:
        final = render_task(cs, pix, zeros, np.full_like(pix, spp - pilot_spp), None, seed,
                            STREAM_FINAL, settings)
        sums.merge_into(pix, final.sums)
    return sums.image().reshape(h, w, 3)


@pytest.fixture
def scene_doc():
    """The example Cornell box at 32 x 32 pixels."""
    return small_scene(32, 32)
