"""Shared fixtures: a REAL redis-server per test session (no fakes anywhere), flushed per test.

`redis_url` starts `redis-server --port N --save '' --appendonly no` in a temporary directory on a
free port, waits for PING, yields redis://127.0.0.1:N/0 and kills the server at the end.
"""
from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_redis(workdir: Path, port: int, *extra: str) -> subprocess.Popen:
    """Start redis-server on 127.0.0.1:port in workdir; wait (<= 10 s) until it answers PING."""
    exe = shutil.which("redis-server")
    if exe is None:
        pytest.fail("redis-server is not on PATH: the service tests need a real Redis 7 "
                    "(apt-get install redis-server)", pytrace=False)
    proc = subprocess.Popen(
        [exe, "--port", str(port), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no",
         "--dir", str(workdir), *extra],
        stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    import redis

    client = redis.Redis(port=port, socket_connect_timeout=0.2)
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
