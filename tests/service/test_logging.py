"""Operations: `tolfarm serve` and `tolfarm worker` log JSON lines carrying job and task ids, and report
configuration errors (bad Redis URL, unreachable Redis, port in use) in one line with exit code 2."""
from __future__ import annotations

import io
import json
import logging
import signal
import socket
import subprocess

import httpx
import pytest
import redis
from conftest import PYTHON, child_env, free_port, stop, wait_for

from service.cli import main
from service.logging_setup import JsonFormatter, log_context


def tolfarm(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([PYTHON, "-m", "service", *args], env=child_env(), **kw)


def json_lines(text: str) -> list[dict]:
    """Every non-empty line of a process's stderr, each of which must be one JSON object."""
    return [json.loads(line) for line in text.splitlines() if line.strip()]


@pytest.mark.parametrize("argv, message", [
    (["serve", "--redis", "redis://127.0.0.1:notaport/0"], "bad Redis URL redis://127.0.0.1:notaport/0: "),
    (["worker", "--redis", "redis://127.0.0.1:99999/0"], "bad Redis URL redis://127.0.0.1:99999/0: Port"),
    (["serve", "--redis", "http://127.0.0.1:6379"], "--redis: must start with redis://"),
    (["serve", "--port", "99999"], "--port 99999: Input should be less than or equal to 65535"),
    (["worker", "--redis", "redis://:hunter2hunter2@127.0.0.1:{port}/0"],
     "cannot reach Redis at redis://:***@127.0.0.1:{port}/0: "),
    (["serve", "--host", "no-such-host.invalid"], "cannot listen on no-such-host.invalid:8000: "),
    # redis-py skips a path that is not a number (database 0) and reads /1/2 as database 12
    (["worker", "--redis", "redis://127.0.0.1:{port}/farm"],
     "bad Redis URL redis://127.0.0.1:{port}/farm: the path '/farm' is not a database number (redis://host:port/0)"),
    (["serve", "--redis", "redis://:hunter2hunter2@127.0.0.1:{port}/1/2"],
     "bad Redis URL redis://:***@127.0.0.1:{port}/1/2: the path '/1/2' is not a database number"),
])
def test_configuration_errors_are_one_line_and_exit_2(argv, message, capsys):
    port = free_port()  # nothing listens there
    argv = [a.format(port=port) for a in argv]
    if argv[0] == "serve" and "--host" in argv:
        argv += ["--insecure-no-auth"]  # get past the no-token loopback rule to the bind itself
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"tolfarm {argv[0]}: error: "), err
    assert message.format(port=port) in err and "hunter2" not in err


@pytest.mark.parametrize("command", ["serve", "worker"])
@pytest.mark.parametrize("env, message", [
    # each said the field alone ("max_width: Input should be ..."), not the variable to fix
    ({"TOLFARM_MAX_WIDTH": "-1"}, "TOLFARM_MAX_WIDTH=-1: Input should be greater than or equal to 1"),
    ({"TOLFARM_LEASE_MS": ""}, "TOLFARM_LEASE_MS=: Input should be a valid integer"),
    ({"TOLFARM_REDIS_HEADROOM": "nan"}, "TOLFARM_REDIS_HEADROOM=nan: Input should be less than 1"),
    ({"REDIS_URL": "http://:hunter2hunter2@x"}, "REDIS_URL: must start with redis://"),  # the one set
    ({"TOLFARM_API_TOKENS": "hunter2"}, "TOLFARM_API_TOKENS: every API token needs at least 16"),
    # misspelt names were ignored without a word, and the farm ran on the default limit
    ({"TOLFARM_MAX_PIXEL": "1000"}, "TOLFARM_MAX_PIXEL (did you mean TOLFARM_MAX_PIXELS?): tolfarm reads no "
                                    "such variable"),
    ({"tolfarm_leasems": "100", "TOLFARM_XYZZY": "1"}, "TOLFARM_XYZZY, tolfarm_leasems (did you mean TOLFARM_LEASE_MS?)"),
])
def test_a_bad_environment_is_one_line_naming_the_variable(command, env, message, monkeypatch, capsys):
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    monkeypatch.setenv("TOLFARM_SERVER", "http://farm:8000")  # the client's variables are not unknown
    assert main([command, "--redis", f"redis://127.0.0.1:{free_port()}/0"] if "REDIS_URL" not in env else [command]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"tolfarm {command}: error: {message}"), err
    assert "hunter2" not in err


def test_a_count_in_float_notation_is_that_count(monkeypatch):
    """README gives the rays cap as 1e13: TOLFARM_MAX_RAYS=1e13 was refused as "not a valid
    integer". A whole number in float notation is read as that integer; a fraction is still refused."""
    from service.settings import Settings

    for value, want in (("1e13", 10**13), (" 2.5E3 ", 2500), ("4096", 4096)):
        monkeypatch.setenv("TOLFARM_MAX_RAYS", value)
        assert Settings().max_rays == want
    monkeypatch.setenv("TOLFARM_MAX_RAYS", "1.5e0")
    with pytest.raises(ValueError, match="valid integer"):
        Settings()


def test_serve_refused_by_its_redis_says_so_in_one_line(redis_url, tmp_path, capsys):
    """A Redis that answers and refuses the API (a database it does not have, a wrong or missing
    password): the API started and then logged a traceback and exited 3 (the database), or
    answered every request 503 'Redis is unreachable, try again shortly' (the password). A Redis
    not reachable at all is still served through (answering 503 until it is back)."""
    from conftest import start_redis

    assert main(["serve", "--redis", redis_url.rsplit("/", 1)[0] + "/99", "--port", str(free_port())]) == 2
    err = capsys.readouterr().err
    assert err == f"tolfarm serve: error: Redis at {redis_url[:-2]}/99 refused the API: DB index is out of range\n"
    port = free_port()
    locked = start_redis(tmp_path, port, password="hunter2hunter2")
    try:
        for url, why in ((f"redis://:wrong-password@127.0.0.1:{port}/0", "invalid username-password pair"),
                         (f"redis://127.0.0.1:{port}/0", "Authentication required")):
            assert main(["serve", "--redis", url, "--port", str(free_port())]) == 2
            err = capsys.readouterr().err
            assert err.count("\n") == 1 and f"refused the API: {why}" in err, err
            assert "wrong-password" not in err
    finally:
        stop(locked)
    # an ACL user that may read but not make the queue's groups: it logged a NoPermissionError
    # traceback and exited 3 (the API's start), as the database did
    r = redis.Redis.from_url(redis_url)
    r.execute_command("ACL", "SETUSER", "reader", "on", ">reader-pass-0123", "~*", "+@read", "+ping", "+hello")
    proc = tolfarm("serve", "--redis", redis_url.replace("redis://", "redis://reader:reader-pass-0123@"),
                   "--port", str(free_port()), stderr=subprocess.PIPE, text=True)
    try:
        _, err = proc.communicate(timeout=30)  # a serve that started, as this one did, does not return
    finally:
        stop(proc)
        r.execute_command("ACL", "DELUSER", "reader")
        r.close()
    assert proc.returncode == 2 and err.count("\n") == 1, err
    assert err.endswith("refused the API: this user has no permissions to run the 'xgroup|create' command\n"), err


def test_a_worker_without_the_password_its_redis_requires_is_told_to_put_it_in_the_url(tmp_path, capsys):
    """A redis-server with requirepass and a REDIS_URL without the password: one line saying what
    to do (it was redis-py's "HELLO must be called with the client already authenticated, otherwise
    the HELLO AUTH <user> <pass> option can be used ..."); a wrong password keeps Redis's words."""
    from conftest import start_redis

    port = free_port()
    proc = start_redis(tmp_path, port, password="s3cret-pass-word")
    try:
        assert main(["worker", "--redis", f"redis://127.0.0.1:{port}/0"]) == 2
        err = capsys.readouterr().err
        assert err == (f"tolfarm worker: error: cannot reach Redis at redis://127.0.0.1:{port}/0: it requires a "
                       "password; give it in the URL, redis://:PASSWORD@host:port/db (or redis://USER:PASSWORD@... "
                       "with ACLs)\n"), err
        assert main(["worker", "--redis", f"redis://:wrong-pass-word@127.0.0.1:{port}/0"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "invalid username-password pair" in err and "wrong-pass" not in err, err
    finally:
        proc.kill()
        proc.wait(5)


def test_a_worker_whose_redis_user_may_not_make_the_groups_is_told_at_start(redis_url, r, capsys):
    """An ACL user allowed to read but not to write the queue's streams: one line and exit 2 at start,
    as for a missing password (it served, then died of a NoPermissionError traceback)."""
    r.execute_command("ACL", "SETUSER", "reader", "on", ">reader-pass-0123", "~*", "+@read", "+ping", "+hello")
    url = redis_url.replace("redis://", "redis://reader:reader-pass-0123@")
    try:
        assert main(["worker", "--redis", url, "--concurrency", "1"]) == 2
    finally:
        r.execute_command("ACL", "DELUSER", "reader")
    err = capsys.readouterr().err
    assert err == (f"tolfarm worker: error: Redis at {redis_url.replace('redis://', 'redis://reader:***@')} refuses this "
                   "worker: this user has no permissions to run the 'xgroup|create' command; the farm's Redis user "
                   "needs the stream, hash and scripting commands\n"), err


@pytest.mark.timeout(60)
def test_serve_on_a_port_in_use_says_so_in_one_line(redis_url):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        proc = tolfarm("serve", "--redis", redis_url, "--port", str(port),
                       stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        out, err = proc.communicate(timeout=50)
    assert proc.returncode == 2
    assert err.decode() == f"tolfarm serve: error: cannot listen on 127.0.0.1:{port}: Address already in use\n"


def _ipv6_loopback() -> bool:
    try:
        with socket.socket(socket.AF_INET6) as s:
            s.bind(("::1", 0))
        return True
    except OSError:
        return False


@pytest.mark.timeout(60)
@pytest.mark.parametrize("host, url_host", [
    ("127.0.0.1", "127.0.0.1"),
    pytest.param("::1", "[::1]", marks=pytest.mark.skipif(not _ipv6_loopback(), reason="no IPv6 loopback")),
])
def test_serve_announces_a_url_that_reaches_it(redis_url, host, url_host):
    """The line announcing the API gives its URL: with --port 0 (any free port) it named port 0
    ("tolfarm API on http://127.0.0.1:0") while it listened on another, and an IPv6 host came out
    as http://::1:PORT; now the bound port, the address in brackets."""
    import re

    proc = tolfarm("serve", "--redis", redis_url, "--host", host, "--port", "0", stdout=subprocess.PIPE,
                   stderr=subprocess.DEVNULL, text=True)
    try:
        lines = [proc.stdout.readline() for _ in range(2)]
        found = re.search(rf"tolfarm API on (http://{re.escape(url_host)}:(\d+)) ", "".join(lines))
        assert found and found[2] != "0", lines
        assert wait_for(lambda: _get(found[1] + "/healthz"), 30, what="the API") == 200
    finally:
        stop(proc)


def _get(url: str) -> int | None:
    try:
        return httpx.get(url, timeout=1).status_code
    except httpx.TransportError:
        return None


@pytest.mark.timeout(180)
def test_api_and_worker_log_json_lines_with_job_and_task_ids(redis_url, r, scene_doc, tmp_path):
    port = free_port()
    logs = {name: open(tmp_path / f"{name}.log", "w+") for name in ("api", "worker")}
    api = tolfarm("serve", "--redis", redis_url, "--port", str(port), stdout=subprocess.DEVNULL,
                  stderr=logs["api"])
    worker = tolfarm("worker", "--redis", redis_url, "--concurrency", "1", stdout=subprocess.DEVNULL,
                     stderr=logs["worker"])
    url = f"http://127.0.0.1:{port}"
    try:
        def up():
            try:
                return httpx.get(url + "/readyz", timeout=1).status_code == 200
            except httpx.TransportError:
                return api.poll() is not None  # exited: the asserts below show its log

        wait_for(up, 60, what="the API")
        with httpx.Client(base_url=url, timeout=30) as c:
            job = c.post("/v1/jobs", json={"scene": scene_doc, "spp": 4, "pilot": {"spp": 2},
                                           "tile_size": 16}).json()["id"]
            wait_for(lambda: c.get(f"/v1/jobs/{job}").json()["state"] == "done", 120, 0.2, "the job")
            assert c.delete(f"/v1/jobs/{job}").status_code == 409  # a write: logged at INFO
            assert c.get("/v1/jobs/0123abc").status_code == 404
        worker.send_signal(signal.SIGTERM)
        assert worker.wait(30) == 0
    finally:
        stop(worker)
        stop(api)
    api_lines = json_lines((tmp_path / "api.log").read_text())
    worker_lines = json_lines((tmp_path / "worker.log").read_text())

    access = [x for x in api_lines if x["logger"] == "tolfarm.api.access"]
    posted = [x for x in access if x["method"] == "POST" and x["path"] == "/v1/jobs"]
    assert posted and posted[0]["status"] == 201 and posted[0]["ms"] >= 0
    refused = [x for x in access if x["method"] == "DELETE"]
    assert refused and refused[0]["job"] == job and refused[0]["status"] == 409
    assert any(x["status"] == 404 and x["job"] == "0123abc" for x in access)
    assert not any(x["method"] == "GET" and x["status"] < 400 for x in access)  # polling is DEBUG

    assert all({"ts", "level", "logger", "pid", "msg"} <= x.keys() for x in api_lines + worker_lines)
    tasks = [x for x in worker_lines if x.get("outcome")]
    assert {x["task"] for x in tasks} == {"p0", "p1", "p2", "p3", "s", "f0", "f1", "f2", "f3"}
    assert all(x["job"] == job and x["worker"] and x["kind"] and x["seconds"] >= 0 for x in tasks)
    assert {x["outcome"] for x in tasks} <= {"committed", "scheduling", "scheduled", "done"}
    assert any("stopped after 9 tasks" in x["msg"] for x in worker_lines)


def test_json_formatter_keeps_context_extras_and_tracebacks():
    out = io.StringIO()
    handler = logging.StreamHandler(out)
    handler.setFormatter(JsonFormatter())
    log = logging.getLogger("tolfarm.test-json")
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    log.propagate = False
    try:
        with log_context(job="j1"), log_context(task="t2"):
            log.info("hello %s", "world", extra={"rays": 12})
        try:
            raise ValueError("bad")
        except ValueError:
            log.exception("failed")
    finally:
        log.removeHandler(handler)
    first, second = json_lines(out.getvalue())
    assert first["msg"] == "hello world" and first["job"] == "j1" and first["task"] == "t2"
    assert first["rays"] == 12 and first["level"] == "info" and first["ts"].endswith("Z")
    assert "job" not in second and second["level"] == "error" and "ValueError: bad" in second["exc"]


def test_python_warnings_are_json_lines_too():
    """A numpy RuntimeWarning (the renderer divides by zero on empty pixels) in a process that
    configured the logs is one JSON line of logger py.warnings, not raw text on stderr."""
    code = ("from service.logging_setup import configure; configure(); import numpy as np; "
            "np.array([1.0]) / np.array([0.0])")
    out = subprocess.run([PYTHON, "-c", code], env=child_env(), capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    lines = json_lines(out.stderr)
    assert [(e["logger"], e["level"]) for e in lines] == [("py.warnings", "warning")]
    assert "RuntimeWarning: divide by zero" in lines[0]["msg"]
