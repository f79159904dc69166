"""Security over HTTP on a real Redis: bearer tokens on every endpoint but /healthz, jobs and scenes
invisible to other tokens, the per-token limit of jobs in flight, the loopback rule of `tolfarm
serve`, Redis with a password (requirepass), and no unpickling / evaluation in the packages."""
from __future__ import annotations

import ast
import json
import shutil
import subprocess
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest
import redis
from conftest import PYTHON, ROOT, ThreadServer, api_settings, child_env, free_port, start_redis, stop

from service import keys
from service.auth import check_bind

ALICE, BOB = "alice-token-0123456789", "bob-token-0123456789ab"
TOKENS = f"alice:{ALICE},{BOB}"  # alice by name, bob by a digest of his token


def job_body(scene_doc, **kw):
    return {"scene": scene_doc, "spp": 2, "pilot": {"spp": 1}, "tile_size": 16, **kw}


@pytest.fixture
def secured(redis_url, r):
    """An API with two tokens, at most 2 jobs in flight each; yields (url, the app)."""
    from service.app import create_app

    app = create_app(api_settings(redis_url, api_tokens=TOKENS, max_jobs_in_flight=2))
    with ThreadServer(app) as srv:
        yield srv.url, app


def client(url: str, token: str | None) -> httpx.Client:
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    return httpx.Client(base_url=url, headers=headers, timeout=30)


def test_every_endpoint_but_healthz_needs_a_token(secured):
    url, app = secured
    operations = [(method, path) for path, item in app.openapi()["paths"].items() for method in item]
    assert len(operations) >= 12
    with client(url, None) as anon, client(url, "not-a-token-of-this-api") as wrong:
        assert anon.get("/healthz").status_code == 200
        for method, path in operations:
            if path == "/healthz":
                continue
            concrete = path.replace("{job_id}", "0" * 32).replace("{scene_id}", "0" * 64).replace(
                "{name}", "samples")
            for c in (anon, wrong):
                resp = c.request(method, concrete, json={})
                assert resp.status_code == 401, (method, path, resp.text)
                assert "token" in resp.json()["detail"] and resp.headers["www-authenticate"].startswith("Bearer")
        basic = anon.get("/v1/jobs", headers={"Authorization": "Basic YWxpY2U6eA=="})
        assert basic.status_code == 401


def test_jobs_and_scenes_are_invisible_to_other_tokens(secured, scene_doc, r):
    from service import keys

    url, _ = secured
    with client(url, ALICE) as alice, client(url, BOB) as bob:
        scene = alice.post("/v1/scenes", json=scene_doc).json()["id"]
        job = alice.post("/v1/jobs", json={"scene_id": scene, "spp": 2, "pilot": {"spp": 1}})
        assert job.status_code == 201, job.text
        jid = job.json()["id"]
        assert r.hget(keys.job(jid), "owner") == b"alice"
        assert alice.get(f"/v1/jobs/{jid}").status_code == 200
        assert alice.get(f"/v1/scenes/{scene}").status_code == 200
        for method, path in [("GET", f"/v1/jobs/{jid}"), ("DELETE", f"/v1/jobs/{jid}"),
                             ("POST", f"/v1/jobs/{jid}/retry"), ("GET", f"/v1/jobs/{jid}/image.png"),
                             ("GET", f"/v1/jobs/{jid}/image.exr"), ("GET", f"/v1/jobs/{jid}/error.exr"),
                             ("GET", f"/v1/jobs/{jid}/summary.json"),
                             ("GET", f"/v1/jobs/{jid}/maps/samples.png"), ("GET", f"/v1/scenes/{scene}")]:
            resp = bob.request(method, path)
            assert resp.status_code == 404, (method, path, resp.text)
            assert "alice" not in resp.text
        assert bob.get("/v1/jobs").json()["total"] == 0
        assert [j["id"] for j in alice.get("/v1/jobs").json()["jobs"]] == [jid]
        assert alice.get("/v1/jobs", params={"state": "queued"}).json()["total"] == 1
        # alice's scene id is no use to bob; the same scene uploaded by bob is his own copy
        stolen = bob.post("/v1/jobs", json={"scene_id": scene, "spp": 2, "pilot": {"spp": 1}})
        assert stolen.status_code == 422 and stolen.json()["detail"][0]["loc"] == ["body", "scene_id"]
        own = bob.post("/v1/scenes", json=scene_doc).json()["id"]
        assert own != scene and bob.post("/v1/jobs", json={"scene_id": own, "spp": 2,
                                                            "pilot": {"spp": 1}}).status_code == 201
        assert alice.delete(f"/v1/jobs/{jid}").json()["state"] == "cancelled"


def test_jobs_in_flight_per_token_are_limited_with_429(secured, scene_doc):
    url, _ = secured
    with client(url, ALICE) as alice, client(url, BOB) as bob:
        ids = [alice.post("/v1/jobs", json=job_body(scene_doc)).json()["id"] for _ in range(2)]
        third = alice.post("/v1/jobs", json=job_body(scene_doc))
        assert third.status_code == 429, third.text
        body = third.json()
        assert body["limit"] == 2 and body["jobs_in_flight"] == 2 and "limit is 2" in body["detail"]
        assert third.headers["retry-after"]
        assert bob.post("/v1/jobs", json=job_body(scene_doc)).status_code == 201  # per token
        alice.delete(f"/v1/jobs/{ids[0]}")
        assert alice.post("/v1/jobs", json=job_body(scene_doc)).status_code == 201


def test_a_retry_is_refused_with_429_at_the_in_flight_limit(secured, scene_doc, r):
    """A retried job is in flight again: at the limit the retry is the submission's 429 (same
    body), and once a job has finished it goes through."""
    from worker.queue import Queue

    url, _ = secured
    with client(url, ALICE) as alice:
        failed = alice.post("/v1/jobs", json=job_body(scene_doc)).json()["id"]
        q = Queue(r, "w")
        d = q.take(block_ms=0)
        assert d.job_id == failed and q.start(d)[1] == 1
        assert q.fail(d, "boom", dead=True) == "dead"
        others = [alice.post("/v1/jobs", json=job_body(scene_doc)).json()["id"] for _ in range(2)]
        retry = alice.post(f"/v1/jobs/{failed}/retry")
        assert retry.status_code == 429, retry.text
        body = retry.json()
        assert body["limit"] == 2 and body["jobs_in_flight"] == 2 and "limit is 2" in body["detail"]
        assert retry.headers["retry-after"]
        assert alice.get(f"/v1/jobs/{failed}").json()["state"] == "failed"
        alice.delete(f"/v1/jobs/{others[0]}")
        again = alice.post(f"/v1/jobs/{failed}/retry")
        assert again.status_code == 200 and again.json()["state"] == "pilot"


def test_jobs_in_flight_limit_holds_under_concurrent_submissions(secured, scene_doc, r):
    """The check and the admission are one Redis script: of many submissions fired at once by one
    token, exactly `limit` (2) are admitted, every other one is a 429 with its JSON body."""
    url, _ = secured
    n = 16
    start = threading.Barrier(n)

    def submit(_):
        with client(url, ALICE) as alice:
            start.wait(30)
            return alice.post("/v1/jobs", json=job_body(scene_doc))

    with ThreadPoolExecutor(n) as pool:
        answers = list(pool.map(submit, range(n)))
    codes = sorted(a.status_code for a in answers)
    assert codes == [201] * 2 + [429] * (n - 2), [a.text for a in answers if a.status_code not in (201, 429)]
    for a in answers:
        if a.status_code == 429:
            body = a.json()
            assert body["limit"] == 2 and body["jobs_in_flight"] == 2 and "limit is 2" in body["detail"]
    admitted = {a.json()["id"] for a in answers if a.status_code == 201}
    owners = [r.hget(keys.job(i.decode()), "owner") for i in r.zrange(keys.JOBS, 0, -1)]
    assert owners.count(b"alice") == 2  # the refused ones left no job behind
    assert all(r.exists(keys.job_tasks(i)) for i in admitted)
    assert sum(1 for _ in r.scan_iter(keys.job_tasks("*"))) == len(owners)  # nor task specs


def test_a_token_list_that_names_no_token_is_refused_not_read_as_no_auth():
    from pydantic import ValidationError

    from service.settings import Settings

    for value in (",", " , ", "  "):
        with pytest.raises(ValidationError, match="names no token"):
            Settings(api_tokens=value)
    assert Settings(api_tokens="").tokens() == {}
    assert list(Settings(api_tokens=", 0123456789abcdef ,").tokens()) == ["0123456789abcdef"]  # stray commas: fine


def test_spaces_around_a_tokens_colon_are_not_part_of_it_and_tokens_no_header_carries_are_refused(redis_url, r):
    """"alice: <token>" gave alice a token with a leading space, which no Bearer header carries
    (its value is stripped): every request of hers was 401. A token with a space or a non-ASCII
    character, which the client refuses to send, and one token given to two owners (the last
    one silently owned it) are refused at start."""
    from pydantic import ValidationError

    from service.app import create_app
    from service.settings import Settings

    spaced = f"alice : {ALICE} ,  {BOB}"
    assert Settings(api_tokens=spaced).tokens() == Settings(api_tokens=TOKENS).tokens()
    with ThreadServer(create_app(api_settings(redis_url, api_tokens=spaced))) as srv, client(srv.url, ALICE) as c:
        assert c.get("/v1/jobs").status_code == 200
    for value, message in ((f"alice:{ALICE[:8]} {ALICE[8:]}", "the token of alice is not printable ASCII"),
                           (f"{ALICE}é", "the token of an unnamed entry is not printable ASCII"),
                           (f"alice:{ALICE},bob:{ALICE}", r"one token is listed twice \(alice, bob\)")):
        with pytest.raises(ValidationError, match=message):
            Settings(api_tokens=value)
    assert Settings(api_tokens=f"alice:{ALICE}, alice:{ALICE}").tokens() == {ALICE: "alice"}  # the same twice: fine


def test_bind_rule_without_tokens():
    assert "loopback only" in check_bind("127.0.0.1", False, False)
    assert "loopback only" in check_bind("::1", False, False)
    assert "tokens configured" in check_bind("0.0.0.0", True, False)
    assert "WARNING" in check_bind("0.0.0.0", False, True)
    for host in ("0.0.0.0", "192.168.1.5", "::", "farm.example.org"):
        with pytest.raises(ValueError, match="--insecure-no-auth"):
            check_bind(host, False, False)
    # the CLI refuses before binding anything: one line, non-zero exit
    env = child_env()
    env.pop("TOLFARM_API_TOKENS", None)
    refused = subprocess.run([PYTHON, "-m", "service", "serve", "--host", "0.0.0.0", "--port",
                              str(free_port())], env=env, capture_output=True, text=True, timeout=60)
    assert refused.returncode != 0 and "refusing to bind to 0.0.0.0" in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1
    # on loopback it serves and says why it is loopback only
    proc = subprocess.Popen([PYTHON, "-m", "service", "serve", "--port", str(free_port())], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert "binds to loopback only" in proc.stdout.readline()
    finally:
        stop(proc)


def run_one_job(url: str, scene_doc: dict) -> None:
    """An API and a worker, both on Redis at `url`, render one small job to done."""
    from service.app import create_app
    from service.redis_conn import connect
    from worker.loop import Worker

    with ThreadServer(create_app(api_settings(url))) as srv, client(srv.url, None) as c:
        job = c.post("/v1/jobs", json=job_body(scene_doc, spp=1, tile_size=32))
        assert job.status_code == 201, job.text
        assert Worker(connect(url), block_ms=50).run(idle_exit=0.5) >= 1
        assert c.get(job.json()["urls"]["self"]).json()["state"] == "done"


def test_workers_and_api_authenticate_to_redis_with_the_url_password(tmp_path, scene_doc):
    """A redis-server with requirepass: the API and a worker with the password in REDIS_URL run a
    job to done; without it (or with a wrong one) the API answers 503 and never echoes it."""
    from service.app import create_app

    port, pw = free_port(), "s3cret-pass-word"
    proc = start_redis(tmp_path, port, password=pw)
    url = f"redis://:{pw}@127.0.0.1:{port}/0"
    try:
        run_one_job(url, scene_doc)
        for bad in (f"redis://127.0.0.1:{port}/0", f"redis://:wrong-{pw}@127.0.0.1:{port}/0"):
            with ThreadServer(create_app(api_settings(bad))) as srv, client(srv.url, None) as c:
                resp = c.get("/v1/jobs")
                assert resp.status_code == 503, resp.text
                assert pw not in resp.text
    finally:
        proc.kill()
        proc.wait(5)


def test_a_redis_that_refuses_the_api_is_a_503_saying_so(tmp_path, scene_doc):
    """Redis answering and refusing the API is a 503 that says so, not 'Redis is unreachable, try
    again shortly (AuthenticationError: HELLO must be called ...)': its password changed under a
    running API (no password in the URL, or a wrong one), or an ACL user not allowed the API's
    commands, which stopped the API's start with a traceback and was a 500 on every request."""
    from service.app import create_app

    port = free_port()
    proc = start_redis(tmp_path, port)
    admin = redis.Redis(port=port)
    try:
        with ThreadServer(create_app(api_settings(f"redis://127.0.0.1:{port}/0"))) as srv, client(srv.url, None) as c:
            assert c.get("/v1/jobs").status_code == 200
            admin.config_set("requirepass", "new-pass-word-0123")
            admin.client_kill_filter(_type="normal", skipme=True)  # the API's authenticated connections
            for resp in (c.get("/v1/jobs"), c.post("/v1/jobs", json=job_body(scene_doc)), c.get("/readyz")):
                assert resp.status_code == 503, resp.text
                assert resp.json()["detail"] == (
                    f"Redis at redis://127.0.0.1:{port}/0 refuses the API: it requires a password and the API's "
                    "Redis URL gives none; the farm's operator must correct the password or user in its Redis URL "
                    "(TOLFARM_REDIS_URL) or in Redis")
        admin = redis.Redis(port=port, password="new-pass-word-0123")
        admin.execute_command("ACL", "SETUSER", "reader", "on", ">reader-pass-0123", "~*", "+@read", "+ping")
        for url, why in ((f"redis://:wrong-pass-0123@127.0.0.1:{port}/0", "invalid username-password pair"),
                         (f"redis://reader:reader-pass-0123@127.0.0.1:{port}/0", "this user has no permissions to run the 'evalsha' command")):
            with ThreadServer(create_app(api_settings(url))) as srv, client(srv.url, None) as c:
                resp = c.post("/v1/jobs", json=job_body(scene_doc))
                assert resp.status_code == 503, resp.text
                body = resp.json()
                assert f"refuses the API: {why}" in body["detail"] and "pass-0123" not in resp.text
                assert body["redis"].endswith(f":***@127.0.0.1:{port}/0")
    finally:
        proc.kill()
        proc.wait(5)


def make_certs(folder: Path) -> tuple[Path, Path, Path]:
    """A throw-away CA and a server certificate for 127.0.0.1 signed by it (openssl CLI)."""
    ca, ca_key, crt, key, csr = (folder / n for n in ("ca.pem", "ca.key", "server.pem", "server.key", "server.csr"))
    (folder / "san.cnf").write_text("subjectAltName=IP:127.0.0.1\n")
    for cmd in (["req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=tolfarm test CA",
                 "-keyout", ca_key, "-out", ca],
                ["req", "-newkey", "rsa:2048", "-nodes", "-subj", "/CN=127.0.0.1", "-keyout", key, "-out", csr],
                ["x509", "-req", "-in", csr, "-CA", ca, "-CAkey", ca_key, "-CAcreateserial", "-days", "1",
                 "-out", crt, "-extfile", folder / "san.cnf"]):
        subprocess.run(["openssl", *map(str, cmd)], check=True, capture_output=True, timeout=60)
    return ca, crt, key


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command to make certificates")
def test_api_and_worker_reach_redis_over_tls(tmp_path, scene_doc):
    """rediss:// as README documents it: a TLS-only redis-server (requirepass too), the API and a
    worker with the CA in the URL run a job to done."""
    from service.app import create_app

    ca, crt, key = make_certs(tmp_path)
    port, pw = free_port(), "tls-pass-word-0123"
    proc = start_redis(tmp_path, port, "--port", "0", "--tls-port", str(port), "--tls-cert-file", str(crt),
                       "--tls-key-file", str(key), "--tls-ca-cert-file", str(ca), "--tls-auth-clients", "no",
                       password=pw, host="127.0.0.1", ssl=True, ssl_ca_certs=str(ca))
    url = f"rediss://:{pw}@127.0.0.1:{port}/0?ssl_ca_certs={ca}"
    try:
        run_one_job(url, scene_doc)
        plain = f"redis://:{pw}@127.0.0.1:{port}/0"  # the same server without TLS: refused, 503
        with ThreadServer(create_app(api_settings(plain))) as srv, client(srv.url, None) as c:
            assert c.get("/v1/jobs").status_code == 503
    finally:
        proc.kill()
        proc.wait(5)


PACKAGES = ("renderer", "worker", "service")
# Loading these turns bytes into arbitrary objects or code: nothing the farm reads may go through them.
FORBIDDEN_MODULES = {"pickle", "cPickle", "dill", "cloudpickle", "marshal", "shelve", "joblib"}
FORBIDDEN_CALLS = {"eval", "exec", "compile", "__import__"}


def test_nothing_is_unpickled_or_evaluated():
    """Every module of the packages, parsed: no import of a pickling module, no call of eval, exec,
    compile or __import__, no yaml.load, no numpy load with allow_pickle."""
    found = []
    files = [p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))]
    assert len(files) > 30
    for path in files:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            where = f"{path.relative_to(ROOT)}:{getattr(node, 'lineno', 0)}"
            if isinstance(node, ast.Import):
                found += [where for a in node.names if a.name.split(".")[0] in FORBIDDEN_MODULES]
            elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] in FORBIDDEN_MODULES:
                found.append(where)
            elif isinstance(node, ast.Call):
                f = node.func
                name = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else ""
                if name in FORBIDDEN_CALLS or (name == "load" and ast.unparse(f).startswith("yaml.")):
                    found.append(f"{where} {name}()")
                if any(k.arg == "allow_pickle" and not (isinstance(k.value, ast.Constant) and k.value.value is False)
                       for k in node.keywords):
                    found.append(f"{where} allow_pickle")
    assert found == []


def test_scenes_are_never_read_from_a_path_a_request_names(http, tmp_path):
    """A path where a scene document belongs is refused as not a scene, and the modules that serve
    requests open no files (the dashboard's fixed package files aside)."""
    secret = tmp_path / "scene.json"
    secret.write_text((ROOT / "examples" / "cornell.json").read_text())
    for body in (str(secret), "examples/cornell.json", {"path": str(secret)}):
        resp = http.post("/v1/scenes", json=body)
        assert resp.status_code == 422, resp.text
        resp = http.post("/v1/jobs", json={"scene": body, "spp": 1, "pilot": {"spp": 1}})
        assert resp.status_code == 422 and "scene" in json.dumps(resp.json()["detail"]), resp.text
    serving = [ROOT / "service" / n for n in ("app.py", "auth.py", "deps.py", "jobs.py", "jobspec.py",
                                              "errors.py", "assembly.py")]
    serving += sorted((ROOT / "service" / "routers").glob("*.py")) + sorted((ROOT / "worker").glob("*.py"))
    opened = []
    for path in serving:
        if path.name == "dashboard.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call):
                f = node.func
                name = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else ""
                if name in ("open", "read_text", "read_bytes", "FileResponse"):
                    opened.append(f"{path.name}:{node.lineno} {name}")
    assert opened == []
