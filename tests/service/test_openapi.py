"""The OpenAPI schema as a client generated from it reads it, against the API's real answers (the
API over HTTP on a real Redis, a job rendered by a real worker)."""
from __future__ import annotations

import pytest

from worker.loop import Worker


def documented(http, path: str, method: str = "get") -> dict:
    return http.get("/openapi.json").json()["paths"][path][method]["responses"]


@pytest.fixture
def done_job(http, scene_doc, r) -> str:
    resp = http.post("/v1/jobs", json={"scene": scene_doc, "spp": 4, "pilot": {"spp": 2}, "tile_size": 16})
    assert resp.status_code == 201, resp.text
    Worker(r, block_ms=50).run(idle_exit=0.5)
    job = resp.json()["id"]
    assert http.get(f"/v1/jobs/{job}").json()["state"] == "done"
    return job


@pytest.mark.timeout(120)
def test_the_binary_outputs_document_the_media_type_they_answer_with(http, done_job):
    for path, media in (("image.png", "image/png"), ("image.exr", "image/x-exr"),
                        ("error.exr", "image/x-exr"), ("maps/{name}.png", "image/png")):
        ok = documented(http, "/v1/jobs/{job_id}/" + path)["200"]
        assert list(ok["content"]) == [media], path
        assert ok["content"][media]["schema"] == {"type": "string", "format": "binary"}
        real = http.get(f"/v1/jobs/{done_job}/" + path.replace("{name}", "samples"))
        assert real.status_code == 200 and real.headers["content-type"] == media, path
