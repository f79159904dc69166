"""The merged image sums a job's outputs start from (service.assembly.write_merged / read_merged):
stored in pieces, so that a merge larger than Redis takes in one value is stored whole, and a
refusal is a warning, never an exception after the response (a bad-input sweep, session 26: a
4096^2 job's 940 MB merge reset the connection on every download and was never stored)."""
from __future__ import annotations

import logging

import numpy as np
import pytest
import redis

from conftest import free_port, start_redis, stop
from renderer.accum import SampleSums
from service import keys
from service.assembly import MERGED_FIELDS, read_merged, write_merged


def sums_of(n: int) -> SampleSums:
    """Merged sums of n pixels with distinct values in every stored field."""
    rng = np.random.default_rng(7)
    s = SampleSums.zeros(n)
    for name in MERGED_FIELDS:
        a = getattr(s, name)
        setattr(s, name, (rng.integers(1, 100, a.shape) if a.dtype.kind == "i" else rng.random(a.shape)).astype(a.dtype))
    return s


@pytest.fixture
def small_redis(tmp_path):
    """A redis-server that takes no value over 1 MB (its proto-max-bulk-len at the minimum)."""
    port = free_port()
    proc = start_redis(tmp_path, port, "--proto-max-bulk-len", "1mb")
    client = redis.Redis(port=port)
    yield client
    client.close()
    stop(proc)


def test_a_merge_over_the_servers_value_limit_is_stored_in_pieces_and_read_back_whole(small_redis, monkeypatch, caplog):
    n = 32 * 1024  # 56 bytes a pixel: ~1.8 MB, over the 1 MB limit
    sums, key = sums_of(n), keys.job_image("big")
    with caplog.at_level(logging.WARNING, logger="service.assembly"):
        # one piece of it all (as one value was stored before): refused, a warning, no exception
        monkeypatch.setattr(keys, "MERGED_PIECE_BYTES", 64 << 20)
        assert write_merged(small_redis, key, sums, 5, ex=60) is False
    assert "were not stored" in caplog.text
    assert read_merged(small_redis, key, n) is None
    assert small_redis.keys("*") == []  # nothing half-written left behind
    monkeypatch.setattr(keys, "MERGED_PIECE_BYTES", 256 << 10)
    assert write_merged(small_redis, key, sums, 5, ex=60) is True
    assert int(small_redis.hget(key, "pieces")) == 8 and 0 < small_redis.ttl(key) <= 60
    got, through = read_merged(small_redis, key, n)
    assert through == 5
    for name in MERGED_FIELDS:
        assert np.array_equal(getattr(got, name), getattr(sums, name)), name
    # a smaller merge replaces it whole: no pieces of the bigger one are left to be read with it
    assert write_merged(small_redis, key, sums_of(100), 6, ex=60) is True
    assert small_redis.hlen(key) == 3 and read_merged(small_redis, key, 100)[1] == 6


def test_a_missing_partial_or_foreign_value_reads_as_no_merge(r):
    key = keys.job_image("j")
    assert read_merged(r, key, 10) is None
    r.set(key, b"a value older code stored")  # another type under the key: WRONGTYPE
    assert read_merged(r, key, 10) is None
    assert write_merged(r, key, sums_of(10), 1, ex=60) and read_merged(r, key, 10)[1] == 1
    r.hdel(key, "0")
    assert read_merged(r, key, 10) is None
    r.hset(key, mapping={"0": b"not packed arrays", "pieces": 1})
    assert read_merged(r, key, 10) is None


def test_a_merge_replaced_while_it_is_read_reads_as_no_merge(r, monkeypatch):
    """A reader takes the pieces one reply each, so a write renamed over them meanwhile (the
    verification task's first round, then the finished job's whole merge) could mix pieces of
    two merges: the version read before and after them tells."""
    monkeypatch.setattr(keys, "MERGED_PIECE_BYTES", 1000)
    key = keys.job_image("j")
    assert write_merged(r, key, sums_of(100), 1, ex=60)
    real_hget, calls = r.hget, []

    def hget(k, field):
        calls.append(field)
        if field == "1" and len(calls) == 2:  # between the first and the second piece
            assert write_merged(r, key, sums_of(100), 2, ex=60)
        return real_hget(k, field)

    monkeypatch.setattr(r, "hget", hget)
    assert read_merged(r, key, 100) is None
    assert read_merged(r, key, 100)[1] == 2  # read again, undisturbed: the new one


def test_a_server_at_its_maxmemory_refuses_the_merge_with_a_warning(tmp_path, caplog):
    port = free_port()
    proc = start_redis(tmp_path, port, "--maxmemory", "3mb", "--maxmemory-policy", "noeviction")
    client = redis.Redis(port=port)
    try:
        with caplog.at_level(logging.WARNING, logger="service.assembly"):
            assert write_merged(client, keys.job_image("j"), sums_of(64 * 1024), 1, ex=60) is False
        assert "were not stored" in caplog.text and client.exists(keys.job_image("j")) == 0
    finally:
        client.close()
        stop(proc)
