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


@pytest.mark.timeout(120)
def test_status_fields_say_their_units_and_values_in_the_schema(http, done_job):
    """The units and the states were comments in the models, which the schema does not carry: a
    client read `created: number`, `eta: number`, a worker's `state: string`."""
    schemas = http.get("/openapi.json").json()["components"]["schemas"]
    for model in ("JobStatus", "StageProgress", "WorkerStatus"):
        for name, field in schemas[model]["properties"].items():
            if field.get("type") in ("number", "integer") or {"type": "number"} in field.get("anyOf", []):
                assert field.get("description"), f"{model}.{name}"
    job = schemas["JobStatus"]["properties"]
    assert "unix seconds" in job["created"]["description"] and "seconds" in job["eta"]["description"]
    assert "verify" in job["stage"]["description"]  # service.keys.VERIFYING, the verification round's
    worker = schemas["WorkerStatus"]["properties"]
    assert "seconds" in worker["heartbeat_age"]["description"]
    for state in ("starting", "idle", "busy", "redis-down", "redis-full", "stopped", "crashed", "lost"):
        assert state in worker["state"]["description"], state
    # the real answers' words are among the documented ones
    assert http.get(f"/v1/jobs/{done_job}").json()["stage"] in job["stage"]["description"]
    states = {w["state"] for w in http.get("/v1/workers").json()["workers"]}
    assert states and all(s in worker["state"]["description"] for s in states)


def test_the_posts_document_a_stalled_body_and_a_full_redis(http, r, scene_doc):
    """POST /v1/scenes answered 507 at Redis's maxmemory and both POSTs 408 for a stalled body
    (service.app.BodyLimit) without either in their schema."""
    for path in ("/v1/scenes", "/v1/jobs"):
        declared = documented(http, path, "post")
        assert {"408", "413", "507"} <= set(declared), path
        assert declared["507"]["content"]["application/json"]["schema"] == {"$ref": "#/components/schemas/ErrorBody"}
    r.config_set("maxmemory-policy", "noeviction")
    r.config_set("maxmemory", int(r.info("memory")["used_memory"]) + 1024)
    try:
        full = http.post("/v1/scenes", json=scene_doc)
    finally:
        r.config_set("maxmemory", 0)
    assert full.status_code == 507 and full.json()["detail"].startswith("Redis is full"), full.text
    assert "507" in documented(http, "/v1/scenes", "post")


@pytest.mark.timeout(120)
def test_summary_json_documents_the_body_it_answers(http, done_job):
    """Its 200 was an empty schema: a client knew nothing of the figures it holds."""
    from jsonschema import Draft202012Validator

    spec = http.get("/openapi.json").json()
    ok = documented(http, "/v1/jobs/{job_id}/summary.json")["200"]["content"]["application/json"]["schema"]
    assert ok == {"$ref": "#/components/schemas/Summary"}
    summary = spec["components"]["schemas"]["Summary"]
    assert {"samples_per_pixel", "rays", "seconds", "measured_stderr", "spec"} <= set(summary["required"])
    body = http.get(f"/v1/jobs/{done_job}/summary.json").json()
    Draft202012Validator({**ok, "components": spec["components"]}).validate(body)
    assert set(body) <= set(summary["properties"])  # nothing answered the schema does not name


def conforms(spec: dict, schema: dict, body) -> None:
    from jsonschema import Draft202012Validator

    Draft202012Validator({**schema, "components": spec["components"]}).validate(body)


def test_health_and_a_stored_scene_document_the_bodies_they_answer(http, scene_doc):
    """Their 200s (and readyz's own 503) were empty schemas or ErrorBody's: a client knew no field."""
    import json

    import httpx

    from service.app import create_app
    from tests.conftest import ROOT, ThreadServer, api_settings, free_port

    spec = http.get("/openapi.json").json()

    def schema_of(path: str, code: str) -> dict:
        return spec["paths"][path]["get"]["responses"][code]["content"]["application/json"]["schema"]

    for path, code, body in (("/healthz", "200", http.get("/healthz").json()),
                             ("/readyz", "200", http.get("/readyz").json())):
        schema = schema_of(path, code)
        assert schema != {}, path
        conforms(spec, schema, body)
        named = spec["components"]["schemas"][schema["$ref"].rsplit("/", 1)[1]]["properties"]
        assert set(body) == set(named), path  # nothing answered the schema does not name
    with ThreadServer(create_app(api_settings(f"redis://127.0.0.1:{free_port()}/0"))) as srv:
        down = httpx.get(srv.url + "/readyz")
    assert down.status_code == 503
    conforms(spec, schema_of("/readyz", "503"), down.json())
    assert set(down.json()) == {"status", "detail", "redis"}
    assert schema_of("/readyz", "503") != {"$ref": "#/components/schemas/ErrorBody"}

    sid = http.post("/v1/scenes", json=scene_doc).json()["id"]
    stored = http.get(f"/v1/scenes/{sid}")
    ok = spec["paths"]["/v1/scenes/{scene_id}"]["get"]["responses"]["200"]
    assert ok["content"]["application/json"]["schema"] == {"type": "object"}
    assert "docs/scene.schema.json" in ok["description"]
    conforms(spec, {"type": "object"}, stored.json())
    conforms(spec, json.loads((ROOT / "docs" / "scene.schema.json").read_text()), stored.json())


def test_every_documented_422_is_the_error_body_the_api_answers(http):
    """Routes that declared no 422 of their own (GET /v1/jobs/{id}, the listing, the outputs)
    published FastAPI's HTTPValidationError, a body the API never sends (service.errors)."""
    spec = http.get("/openapi.json").json()
    assert "ValidationError" not in str(spec)  # HTTPValidationError's and its items' alike
    declared = {(method, path): ops["responses"]["422"]["content"]["application/json"]["schema"]
                for path, methods in spec["paths"].items() for method, ops in methods.items()
                if "422" in ops["responses"]}
    assert ("get", "/v1/jobs/{job_id}") in declared and ("get", "/v1/jobs") in declared
    # real 422s: the listing's bad query (pydantic's, through the handler) and a route's own check
    real = [http.get("/v1/jobs", params={"limit": "many"}), http.delete("/v1/jobs/abc", params={"x": 1})]
    for resp in real:
        assert resp.status_code == 422, resp.text
        for schema in declared.values():
            conforms(spec, schema, resp.json())
    assert all(s == {"$ref": "#/components/schemas/ErrorBody"} for s in declared.values())
