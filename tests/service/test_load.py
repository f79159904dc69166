"""bench/load.py's run, short: 10 small jobs submitted at once and 50 status polls per second for
5 s against the API (uvicorn) on a real Redis with a worker process serving: no error, every job
completes. Latencies are the benchmark's business (bench/load.py), not asserted here."""
from __future__ import annotations

import asyncio
import importlib.util
import subprocess
import sys

import pytest
from conftest import PYTHON, ROOT, child_env, stop


def bench_load():
    spec = importlib.util.spec_from_file_location("bench_load", ROOT / "bench" / "load.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_load"] = module  # its dataclasses look their module up while being built
    spec.loader.exec_module(module)
    return module


@pytest.mark.timeout(240)
def test_short_load_has_no_errors_and_every_job_completes(api, r, redis_url):
    load = bench_load()
    worker = subprocess.Popen([PYTHON, "-m", "service", "worker", "--redis", redis_url, "--concurrency", "1"],
                              env=child_env(), stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    try:
        res = asyncio.run(load.run_load(api, load.small_job(), jobs=10, seconds=5, rate=50, drain_timeout=180))
    finally:
        stop(worker)
    assert res.errors == []
    assert res.polls == 250
    assert res.states == {"done": 10} and res.jobs_done == 10
