"""Property-based fuzzing of the whole API from its own OpenAPI schema (schemathesis): the real app
under uvicorn on the session's real Redis, with an API token, a bounded number of examples per
operation. Every response must be a non-5xx that the schema declares (status, content type and
body schema)."""
from __future__ import annotations

import pytest
import schemathesis
from conftest import ThreadServer, api_settings
from hypothesis import HealthCheck, Phase, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (content_type_conformance, response_schema_conformance,
                                               status_code_conformance)

TOKEN = "fuzz-token-0123456789"
EXAMPLES = 10  # per operation and generation mode: ~450 requests, 20-40 s on 2 busy cores
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]
CALLS = {"n": 0, "by_status": {}}


@pytest.fixture(scope="module")
def api_schema(redis_url):
    from service.app import create_app

    app = create_app(api_settings(redis_url, api_tokens=TOKEN, max_body_bytes=1 << 20))
    with ThreadServer(app) as srv:
        yield schemathesis.openapi.from_url(srv.url + "/openapi.json")
    print(f"\nfuzz: {CALLS['n']} requests, by status {dict(sorted(CALLS['by_status'].items()))}")


schema = schemathesis.pytest.from_fixture("api_schema")


@schema.parametrize()
@settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
          phases=[Phase.explicit, Phase.generate], suppress_health_check=list(HealthCheck))
def test_api_fuzz_no_5xx_and_responses_match_the_schema(case):
    resp = case.call_and_validate(headers={"Authorization": f"Bearer {TOKEN}"}, checks=CHECKS, timeout=30)
    CALLS["n"] += 1
    CALLS["by_status"][resp.status_code] = CALLS["by_status"].get(resp.status_code, 0) + 1
