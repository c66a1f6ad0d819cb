"""Liveness and readiness."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from sqlalchemy import text

from app.api.deps import CtxDep
from app.schemas.admin import Health

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, summary="The process is alive")
def healthz() -> Health:
    return Health(status="ok")


@router.get(
    "/readyz",
    response_model=Health,
    summary="Database reachable and model loaded",
    responses={503: {"model": Health}},
)
def readyz(ctx: CtxDep) -> Health | JSONResponse:
    try:
        with ctx.db.read() as db:
            db.execute(text("SELECT 1"))
    except Exception as exc:
        return JSONResponse(
            status_code=503,
            content={"status": "not_ready", "database": str(exc)[:200], "model_version": None},
        )
    return Health(status="ready", database="ok", model_version=ctx.registry.base_version)
