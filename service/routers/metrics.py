"""GET /metrics: the farm's Prometheus metrics, computed from Redis at scrape time (service/metrics.py).
With API tokens configured the scraper sends one too (Prometheus `authorization: {credentials: ...}`)."""
from __future__ import annotations

from fastapi import APIRouter, Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest

from service.auth import PROTECTED
from service.deps import RedisDep
from service.metrics import FarmCollector

router = APIRouter(tags=["operations"], **PROTECTED)  # farm-wide figures: a token's business


@router.get("/metrics", response_class=Response,
            responses={200: {"content": {CONTENT_TYPE_LATEST: {}}, "description": "Prometheus text format"}})
def metrics(r: RedisDep):
    registry = CollectorRegistry(auto_describe=False)  # per scrape: nothing is kept in the process
    registry.register(FarmCollector(r))
    return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)
