"""docker-compose.yml against the code it runs: the API's command must pass the API's own start-up
checks with the environment compose gives it (it was once refused at every start: 0.0.0.0 without
tokens), and its health check must use an endpoint that answers without a token
(tests/service/test_auth.py: every endpoint but /healthz needs one). Docker itself is not run."""
from __future__ import annotations

from pathlib import Path

import yaml

from service.auth import check_bind

COMPOSE = Path(__file__).parents[2] / "docker-compose.yml"


def services() -> dict:
    return yaml.safe_load(COMPOSE.read_text())["services"]  # `<<:` merges the shared x-tolfarm block


def flag(command: list[str], name: str, default: str) -> str:
    return command[command.index(name) + 1] if name in command else default


def test_the_api_service_passes_the_bind_check_with_the_environment_compose_gives_it():
    api = services()["api"]
    cmd = api["command"]
    assert cmd[:2] == ["tolfarm", "serve"], cmd
    tokens = api["environment"].get("TOLFARM_API_TOKENS", "")
    check_bind(flag(cmd, "--host", "127.0.0.1"), bool(tokens), "--insecure-no-auth" in cmd)  # no ValueError
    assert tokens.startswith("${TOLFARM_API_TOKENS:?"), tokens  # compose stops at once when it is unset


def test_the_health_check_needs_no_token_and_every_service_reaches_redis():
    svc = services()
    probe = " ".join(svc["api"]["healthcheck"]["test"])
    assert "/healthz" in probe and "/readyz" not in probe, probe
    for name in ("api", "worker"):
        assert svc[name]["environment"]["REDIS_URL"].endswith("@redis:6379/0"), name
    worker = svc["worker"]["command"]
    assert worker[:2] == ["tolfarm", "worker"] and int(flag(worker, "--concurrency", "1")) >= 1
