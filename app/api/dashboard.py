"""The live dashboard: one HTML page and its static files (uPlot vendored), served by the service itself.

The page holds no data of its own: it calls the same /v1 routes and WebSocket with the token the user
types in (kept in the tab's sessionStorage), so it sees exactly what that token may see. ``/me`` tells
the page which controls the token's role may use (acknowledge, history), so it never offers a button
the API would refuse.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from app.api.deps import PrincipalDep
from app.schemas.admin import DashboardMe

STATIC_DIR = Path(__file__).resolve().parents[1] / "static"
router = APIRouter(include_in_schema=False)


@router.get("/dashboard")
def dashboard_page() -> FileResponse:
    # no-store: a new release's page and scripts are picked up on reload
    return FileResponse(STATIC_DIR / "dashboard.html", headers={"Cache-Control": "no-store"})


@router.get("/dashboard/api/me")
def me(principal: PrincipalDep) -> DashboardMe:
    privileged = principal.role in ("admin", "clinician")
    return DashboardMe(
        role=principal.role,
        session_id=principal.session_id,
        may_acknowledge=privileged,
        may_read_history=privileged,
    )


def install(app: FastAPI) -> None:
    app.include_router(router)
    app.mount("/dashboard/static", StaticFiles(directory=STATIC_DIR), name="dashboard-static")
