"""Liveness and readiness."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from sqlalchemy import text

from app.api.deps import CtxDep, example_response
from app.schemas import examples as ex
from app.schemas.admin import Health

router = APIRouter(tags=["health"])
ALIVE = {"status": "ok", "database": None, "model_version": None}
READY = {"status": "ready", "database": "ok", "model_version": ex.MODEL_VERSION}


@router.get(
    "/healthz",
    response_model=Health,
    summary="The process is alive",
    responses={200: example_response("Alive", ok=("the process answers", ALIVE))},
)
def healthz() -> Health:
    return Health(status="ok")


@router.get(
    "/readyz",
    response_model=Health,
    summary="Database reachable and model loaded",
    responses={
        200: example_response("Ready to serve", ready=("database reachable, model loaded", READY)),
        503: {
            "model": Health,
            **example_response(
                "Not ready",
                database_down=(
                    "the database cannot be reached",
                    {
                        "status": "not_ready",
                        "database": "(sqlite3.OperationalError) unable to open database file",
                        "model_version": None,
                    },
                ),
            ),
        },
    },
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
