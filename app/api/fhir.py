"""FHIR R4: POST /v1/sessions/{id}/observations (an Observation or a Bundle of them, as readings)."""

from __future__ import annotations

import json

from fastapi import APIRouter, Request
from starlette.concurrency import run_in_threadpool

from app.api.deps import ERRORS, CtxDep, PrincipalDep, SessionIdPath, example_response
from app.errors import Invalid
from app.schemas import examples as ex
from app.schemas.readings import IngestOut
from app.services import fhir

router = APIRouter(prefix="/v1/sessions/{session_id}", tags=["fhir"], responses=ERRORS)

OBSERVATION_EXAMPLE = {
    "resourceType": "Observation",
    "status": "final",
    "code": {"coding": [{"system": fhir.LOINC, "code": fhir.MAP_CODE, "display": "Mean blood pressure"}]},
    "effectiveDateTime": "2026-12-13T09:00:00Z",
    "valueQuantity": {"value": 72.4, "unit": "mmHg", "system": fhir.UCUM, "code": "mm[Hg]"},
}


@router.post(
    "/observations",
    response_model=IngestOut,
    summary="Post FHIR R4 MAP Observations (an Observation or a Bundle) as readings",
    responses={
        200: example_response(
            "Committed, exactly as for POST .../readings",
            warming_up=("the encoder window is not full yet", ex.INGEST_WARMING_UP),
            ok=("window full: the recommendation after the latest reading", ex.INGEST_OK),
        )
    },
    description=(
        "LOINC 8478-0 in mm[Hg] with effectiveDateTime; the same validation and idempotency as "
        "POST .../readings. The seq is the `urn:rdss:reading-seq` identifier, else the slot on the "
        "session's sample grid (docs/API.md, FHIR)."
    ),
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                media: {
                    "schema": {"type": "object", "description": "A FHIR R4 Observation or Bundle"},
                    "examples": {
                        "observation": {"summary": "one MAP Observation", "value": OBSERVATION_EXAMPLE},
                        "bundle": {
                            "summary": "a Bundle of one Observation",
                            "value": {
                                "resourceType": "Bundle",
                                "type": "collection",
                                "entry": [{"resource": OBSERVATION_EXAMPLE}],
                            },
                        },
                    },
                }
                for media in (fhir.FHIR_JSON, "application/json")
            },
        }
    },
)
async def post_observations(
    session_id: SessionIdPath, request: Request, ctx: CtxDep, principal: PrincipalDep
) -> IngestOut:
    raw = await request.body()
    try:
        body = json.loads(raw)
    except (ValueError, UnicodeDecodeError):
        raise Invalid("the body is not JSON", field=None) from None
    return await run_in_threadpool(fhir.ingest_observations, ctx, principal, session_id, body)
