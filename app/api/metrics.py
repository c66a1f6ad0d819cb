"""GET /metrics: the Prometheus text exposition (no auth, like /healthz: it holds no patient data)."""

from __future__ import annotations

from fastapi import APIRouter, Response

from app.observability import metrics

router = APIRouter(tags=["health"])


@router.get(
    "/metrics",
    summary="Prometheus metrics",
    response_class=Response,
    responses={200: {"description": "Prometheus text format 0.0.4", "content": {"text/plain": {}}}},
    include_in_schema=False,
)
def prometheus_metrics() -> Response:
    body, content_type = metrics.exposition()
    return Response(content=body, media_type=content_type)
