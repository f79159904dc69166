"""Multi-host: Redis, the API and two workers each in a network namespace of its own, with its own
address on a bridge the test creates (veth pairs), as if on four hosts. The test process (root
namespace, the bridge's address) submits one job over HTTP to the API's address; the workers reach
Redis only through its address. The image must equal the local render bit for bit.

Needs root (CAP_NET_ADMIN) and `ip` (iproute2); skipped, saying why, where namespaces cannot be
created. Everything the test creates (namespaces, veth pairs, bridge, processes) is removed after it,
whatever happens.
"""
from __future__ import annotations

import secrets
import shutil
import subprocess

import httpx
import numpy as np
import pytest
from conftest import PYTHON, child_env, reference_image, small_scene, stop, wait_for

from service import keys

from service.redis_conn import connect

HOSTS = ("redis", "api", "w1", "w2")


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20, check=check)


class Network:
    """A bridge in the root namespace (address .1) and one namespace per host (.2, .3, ...), each
    joined to the bridge by a veth pair. Names carry a random tag so parallel runs do not clash."""

    def __init__(self, hosts: tuple[str, ...]):
        self.tag = secrets.token_hex(3)
        self.subnet = f"10.{200 + secrets.randbelow(50)}.{secrets.randbelow(250)}"
        self.bridge = f"tfbr{self.tag}"
        self.ns = {h: f"tf-{self.tag}-{h}" for h in hosts}
        self.addr = {h: f"{self.subnet}.{i + 2}" for i, h in enumerate(hosts)}
        self.gateway = f"{self.subnet}.1"
        self._made: list[tuple[str, ...]] = []  # undo commands, run in reverse

    def create(self) -> None:
        ip("link", "add", self.bridge, "type", "bridge")
        self._made.append(("link", "del", self.bridge))
        ip("addr", "add", f"{self.gateway}/24", "dev", self.bridge)
        ip("link", "set", self.bridge, "up")
        for i, (host, ns) in enumerate(self.ns.items()):
            ip("netns", "add", ns)
            self._made.append(("netns", "del", ns))
            outside, inside = f"tfv{self.tag}{i}", f"tfp{self.tag}{i}"
            ip("link", "add", outside, "type", "veth", "peer", "name", inside)
            self._made.append(("link", "del", outside))  # deleting one end deletes the pair
            ip("link", "set", inside, "netns", ns)
            ip("link", "set", outside, "master", self.bridge)
            ip("link", "set", outside, "up")
            ip("-n", ns, "addr", "add", f"{self.addr[host]}/24", "dev", inside)
            ip("-n", ns, "link", "set", inside, "up")
            ip("-n", ns, "link", "set", "lo", "up")

    def destroy(self) -> None:
        for cmd in reversed(self._made):
            ip(*cmd, check=False)
        self._made.clear()

    def popen(self, host: str, *argv: str, **env: str) -> subprocess.Popen:
        """Run argv inside the host's namespace (`ip netns exec` execs it: the pid is argv's)."""
        return subprocess.Popen(["ip", "netns", "exec", self.ns[host], *argv], env={**child_env(), **env},
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


@pytest.fixture
def network():
    if shutil.which("ip") is None:
        pytest.skip("multi-host test needs iproute2's `ip` to create network namespaces")
    net = Network(HOSTS)
    try:
        net.create()
    except subprocess.CalledProcessError as exc:
        net.destroy()
        pytest.skip(f"cannot create network namespaces / veth pairs here (needs root, CAP_NET_ADMIN): "
                    f"`{' '.join(exc.cmd)}` said {exc.stderr.strip()!r}")
    try:
        yield net
    finally:
        net.destroy()
        left = ip("netns", "list").stdout
        assert net.tag not in left, f"namespaces left behind: {left}"


def _alive(procs: dict[str, subprocess.Popen]) -> None:
    for name, p in procs.items():
        if p.poll() is not None:
            pytest.fail(f"{name} exited with {p.returncode}: {p.stdout.read().decode()[-2000:]}",
                        pytrace=False)


@pytest.mark.timeout(240)
def test_one_job_across_four_namespaces_matches_local_render_bit_for_bit(network, tmp_path):
    net = network
    redis_url = f"redis://{net.addr['redis']}:6379/0"
    api_url = f"http://{net.addr['api']}:8000"
    procs: dict[str, subprocess.Popen] = {}
    # The API listens on a non-loopback address, so it needs API tokens (service/auth.py).
    token = secrets.token_hex(16)
    auth = {"Authorization": f"Bearer {token}"}
    try:
        procs["redis"] = net.popen("redis", shutil.which("redis-server") or "redis-server",
                                   "--bind", net.addr["redis"], "--port", "6379", "--protected-mode", "no",
                                   "--save", "", "--appendonly", "no", "--dir", str(tmp_path))
        r = connect(redis_url, retries=1, timeout=1.0)

        def redis_up():
            _alive(procs)
            try:
                return r.ping()
            except Exception:
                return False

        wait_for(redis_up, 15, 0.1, "redis-server in its namespace")
        me = (PYTHON, "-m", "service")
        procs["api"] = net.popen("api", *me, "serve", "--redis", redis_url, "--host", net.addr["api"],
                                 "--port", "8000", TOLFARM_API_TOKENS=f"multihost:{token}")
        for w in ("w1", "w2"):
            procs[w] = net.popen(w, *me, "worker", "--redis", redis_url, "--concurrency", "1")

        def farm_up():
            _alive(procs)
            try:
                ready = httpx.get(api_url + "/readyz", headers=auth, timeout=1).status_code == 200
                workers = httpx.get(api_url + "/v1/workers", headers=auth, timeout=1).json()["workers"]
                # both past their warm-up's "starting": one still warming let the other take every
                # tile, and the job's both-workers assertion failed (once, under a sweep's load)
                return ready and sum(w["state"] in keys.WORKER_SERVING for w in workers) == 2
            except httpx.TransportError:
                return False

        wait_for(farm_up, 60, 0.2, "the API and two worker heartbeats")
        # Each worker is a client of Redis from its own address: the four "hosts" really talk over
        # the bridge (the API's and the workers' connections come from their namespaces' addresses).
        peers = {c["addr"].rsplit(":", 1)[0] for c in r.client_list()}
        assert {net.addr["api"], net.addr["w1"], net.addr["w2"]} <= peers, peers

        doc, spp, pilot_spp, seed = small_scene(48, 48), 6, 2, 11
        with httpx.Client(base_url=api_url, headers=auth, timeout=30) as c:
            resp = c.post("/v1/jobs", json={"scene": doc, "spp": spp, "pilot": {"spp": pilot_spp},
                                            "seed": seed, "tile_size": 8})
            assert resp.status_code == 201, resp.text
            urls = resp.json()["urls"]

            def finished():
                _alive(procs)
                st = c.get(urls["self"]).json()
                return st if st["state"] in ("done", "failed", "cancelled") else None

            st = wait_for(finished, 120, 0.2, "the job to finish")
            assert st["state"] == "done", st["error"]
            assert st["progress"]["pilot"]["tasks_done"] == 36
            exr = c.get(urls["image_exr"])
            workers = c.get("/v1/workers").json()["workers"]
        assert exr.status_code == 200
        path = tmp_path / "img.exr"
        path.write_bytes(exr.content)
        from service import images
        from service.assembly import image, merge_results
        from service.jobs import JobStore

        ref = reference_image(doc, spp, pilot_spp, seed)
        assert np.array_equal(images.read_exr(path), ref.astype(np.float32))
        merged = merge_results(JobStore(r).results(st["id"]), 48 * 48)
        assert np.array_equal(image(merged.sums, 48, 48), ref)
        # rendered across both workers
        total = 36 + 1 + st["progress"]["final"]["tasks_total"]
        assert sorted(w["pid"] for w in workers) == sorted(procs[w].pid for w in ("w1", "w2"))
        assert sum(w["tiles_done"] for w in workers) == total
        assert all(w["tiles_done"] >= 1 for w in workers), workers
        r.close()
    finally:
        for name in ("w1", "w2", "api", "redis"):
            if name in procs:
                stop(procs[name])
